"""grasp_demo: multi-view grasp-strategy captioning for a soft multi-fingered hand.

Nothing is imported eagerly here, so ``import grasp_demo`` stays cheap and has no side effects.
"""

__version__ = "0.1.0"
