"""The grasp-strategy captioner: modules, config, decoding, explanations and the Markov baseline.

Only ``nn.Module``s, config dataclasses and tensor functions live here: no file I/O, no devices.
"""

from .augment import AugmentConfig, augment_batch
from .batch import Batch, Targets
from .config import GraspNetConfig
from .decode import Hypothesis, LSTMStepper, beam_search, greedy, sample
from .explain import Explanation, grad_cam
from .markov import MarkovModel
from .net import GraspNet
from .pooling import ViewPool
from .vocab import DEFAULT_VOCAB, decode, encode, pack_targets, scene_targets

__all__ = [
    "AugmentConfig", "augment_batch", "GraspNetConfig", "Hypothesis", "LSTMStepper", "beam_search",
    "greedy", "sample", "Explanation", "grad_cam", "MarkovModel", "GraspNet", "ViewPool",
    "DEFAULT_VOCAB", "decode", "encode", "pack_targets", "scene_targets", "Batch", "Targets",
]
