"""Datasets as in-memory ``SceneSet``s: loaded from a spec-format folder, or freshly generated."""

from __future__ import annotations

import os

from ..model.batch import SceneSet


def load_scene_set(data_dir: str | os.PathLike, size: int) -> SceneSet:
    """A spec-format dataset folder as an in-memory SceneSet (views resized to ``size``)."""
    from .dataset_io import load_dataset

    records, views = load_dataset(data_dir)
    return scene_set_of(zip(records, views), size)


def scene_set_of(pairs, size: int) -> SceneSet:
    """(record, views) pairs, as ``generate`` yields them or ``load_dataset``'s two lists zipped,
    as a SceneSet (read one at a time: a generator is never held whole)."""
    return SceneSet.from_items(((v, r.label, r.valid, r.scene) for r, v in pairs), size)


def generated_scene_set(n: int, seed: int, *, size: int, n_views: int = 6, families=None,
                        jitter: bool = False, margins: bool = False, balanced: bool = False,
                        near: float = 0.0, near_band: float = 0.3,
                        near_strategies: tuple[str, ...] | None = None,
                        hard_share: float = 0.0, workers: int = 2,
                        progress: bool = True) -> SceneSet:
    """``n`` freshly generated scenes (deterministic in the arguments) as a SceneSet."""
    from ..world.sampler import SamplerOptions
    from .generate import generate

    options = SamplerOptions(balanced=balanced, margins=margins,
                             families=tuple(families) if families else None, jitter=jitter,
                             near=near, near_band=near_band, near_strategies=near_strategies,
                             hard_share=hard_share)
    items = generate(n, seed, n_views=n_views, size=size, options=options, workers=workers,
                     progress=progress)
    return scene_set_of(items, size)
