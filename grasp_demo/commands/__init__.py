"""The command-line commands of ``python -m grasp_demo``; the library never imports them."""
