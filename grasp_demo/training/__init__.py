"""Training: the loop (``fit``, ``train_one_epoch``), evaluation and fine-tuning."""
