"""Generate labelled GraspWorld datasets: sample scenes, render their views, draw their labels.

Every scene depends only on (seed, index) and the options, so the output is the same, byte for byte,
whatever the number of worker processes.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
from collections.abc import Callable, Iterator
from contextlib import closing
from dataclasses import asdict
from functools import partial
from pathlib import Path
from typing import TypeVar

import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from .. import __version__
from ..spec import MAX_VIEWS
from ..world.camera import nominal_azimuths
from ..world.labeler import valid_sequences
from ..world.sampler import SamplerOptions, family_names, sample_scene
from .dataset_io import PngViews, Record, partial_folder, write_manifest, write_scene

T = TypeVar("T")

# What the generator accepts (the CLI checks the same bounds).
MIN_SIZE = 1            # §3: any S is accepted (a tiny view shows next to nothing)
MAX_SIZE = 2048         # a guard against typos (6 views at 2048 px are 25 MB a scene)
MAX_WORKERS = 64
# --facets: a coarse mesh to a fine one (0: exact surfaces); a multiple of 4, so that the mesh
# has vertices at the object's extremes along its axes and keeps its w, l and h exactly.
MIN_FACETS, MAX_FACETS = 8, 64
LABEL_STREAM = 1        # the label's random stream is default_rng([seed, index, LABEL_STREAM])
# BLAS threads a worker process uses (None: the library's own count, one per core). The workers
# already fill the cores; OpenBLAS's threads, which spin while they wait, only slowed them.
WORKER_BLAS_THREADS: int | None = 1
CHUNK = 16  # scenes a worker takes at a time
RENDERER = "grasp_demo.world.render"  # imported by make_scene, preloaded by the forkserver


def scene_id(index: int) -> str:
    """The id of scene ``index``: s000042 (more digits past a million)."""
    return f"s{index:06d}"


def draw_label(valid: dict[str, float], seed: int, index: int) -> list[str]:
    """Draw scene ``index``'s label from its valid distribution; deterministic in (seed, index)."""
    keys = list(valid)
    p = np.array([valid[k] for k in keys], dtype=np.float64)
    rng = np.random.default_rng([seed, index, LABEL_STREAM])
    return keys[int(rng.choice(len(keys), p=p / p.sum()))].split(" ")


def check_args(n: int, seed: int, n_views: int, size: int, options: SamplerOptions,
               workers: int) -> None:
    """Raise ValueError, with a message a user can act on, for any argument out of bounds."""
    if n < 1:
        raise ValueError(f"the number of scenes must be at least 1, got {n}")
    if seed < 0:
        raise ValueError(f"the seed must be a non-negative integer, got {seed}")
    if not 1 <= n_views <= MAX_VIEWS:
        raise ValueError(f"the number of views must be from 1 to {MAX_VIEWS}, got {n_views}")
    if not MIN_SIZE <= size <= MAX_SIZE:
        raise ValueError(f"the view size must be from {MIN_SIZE} to {MAX_SIZE} pixels, got {size}")
    if not 1 <= workers <= MAX_WORKERS:
        raise ValueError(f"the number of workers must be from 1 to {MAX_WORKERS}, got {workers}")
    options.check()
    if not 1 <= options.supersample <= 4:
        raise ValueError(f"supersample must be from 1 to 4 rays a side, got {options.supersample}")
    check_facets(options.facets)
    if options.families is not None:
        known = family_names()
        unknown = [f for f in options.families if f not in known]
        if unknown or not options.families:
            raise ValueError(f"unknown shape famil{'y' if len(unknown) == 1 else 'ies'} "
                             f"{', '.join(unknown) or '(none given)'}; choose from: "
                             f"{', '.join(known)}")


def check_facets(k: int) -> None:
    """Raise ValueError unless k is 0 or a multiple of 4 from MIN_FACETS to MAX_FACETS (the one
    place the rule lives; ``generate --facets`` parses with it)."""
    if k and not (MIN_FACETS <= k <= MAX_FACETS and k % 4 == 0):
        raise ValueError(f"facets must be 0 (exact surfaces) or a multiple of 4 from "
                         f"{MIN_FACETS} to {MAX_FACETS} segments around, got {k}")


def make_scene(seed: int, index: int, n_views: int = 6, size: int = 128,
               options: SamplerOptions = SamplerOptions()) -> tuple[Record, np.ndarray]:
    """Scene ``index`` of the set made with ``seed``: its record and its (V, S, S) uint8 views."""
    # imported here: loading the compiled renderer takes about 0.5 s, which the commands that
    # only read this module's bounds (the CLI's parser) need not pay; the forkserver preloads it
    from ..world.render import render_views
    scene = sample_scene(seed, index, options)
    views = render_views(scene, n_views=n_views, size=size, jitter=options.jitter,
                         supersample=options.supersample, object_texture=options.object_texture,
                         facets=options.facets)
    valid = valid_sequences(scene.dims)
    sid = scene_id(index)
    record = Record(id=sid, views=[f"{sid}/v{k:02d}.png" for k in range(n_views)],
                    azimuth_deg=[float(a) for a in nominal_azimuths(n_views)],
                    label=draw_label(valid, seed, index), valid=valid, scene=scene.to_manifest())
    return record, views


def _make_written(seed: int, n_views: int, size: int, options: SamplerOptions, folder: str,
                  index: int) -> Record:
    """Make scene ``index`` and write its views into the dataset ``folder`` being made: the
    workers encode and write in parallel, and only the record crosses back to the parent."""
    record, views = make_scene(seed, index, n_views, size, options)
    return write_scene(Path(folder), record, PngViews.encode(views))


def _worker_init(blas_threads: int | None) -> None:
    """Workers ignore Ctrl-C: the parent gets it, stops the pool and cleans up, so one interrupt
    gives one message instead of a traceback per worker. Each uses ``blas_threads`` BLAS threads
    (the bits are the same: a thread computes each product's element as one thread would)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if blas_threads is not None:
        threadpool_limits(blas_threads, user_api="blas")  # holds until the worker exits


def _mp_context() -> mp.context.BaseContext:
    """forkserver where there is one: workers start clean (no threads or locks inherited from a
    parent that imported torch or runs a web server), and only once. The server imports the
    generator, its compiled renderer and Qhull before it forks, so a pool then starts in about
    0.1 s instead of 0.7 on 2 cores (each set of scenes, a retraining's among them, starts a
    pool)."""
    methods = mp.get_all_start_methods()
    if "forkserver" not in methods:
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    # no effect once the server runs
    ctx.set_forkserver_preload([__name__, RENDERER, "scipy.spatial"])
    return ctx


def generate(n: int, seed: int = 0, n_views: int = 6, size: int = 128,
             options: SamplerOptions = SamplerOptions(), workers: int = 2,
             progress: bool = True) -> Iterator[tuple[Record, np.ndarray]]:
    """Yield (record, views) for scenes 0..n-1, in index order.

    Args:
        n: number of scenes.
        seed: the set's seed; scene ``i`` depends only on (seed, i) and the options.
        n_views: views per scene (1..12), at the nominal azimuths of §3.
        size: view size in pixels.
        options: sampler options (balanced, margins, families, jitter, near).
        workers: processes rendering in parallel (1: render in this process).
        progress: show a tqdm progress bar on stderr.
    Raises:
        ValueError: for an argument out of bounds (checked before any work starts).
    """
    check_args(n, seed, n_views, size, options, workers)
    job = partial(make_scene, seed, n_views=n_views, size=size, options=options)  # job(index)
    return _run(job, n, workers, progress)


def _run(job: Callable[[int], T], n: int, workers: int, progress: bool) -> Iterator[T]:
    """``job(i)`` for i in 0..n-1, in index order, on ``workers`` processes (1: this one)."""
    bar = tqdm(total=n, desc="generate", unit="scene", disable=not progress, dynamic_ncols=True)
    pool = None
    try:
        if workers == 1 or n == 1:
            results: Iterator[T] = map(job, range(n))
        else:
            pool = _mp_context().Pool(min(workers, n), initializer=_worker_init,
                                      initargs=(WORKER_BLAS_THREADS,))
            chunk = max(1, min(CHUNK, n // (workers * 8)))
            results = pool.imap(job, range(n), chunksize=chunk)
        for item in results:
            yield item
            bar.update(1)
        if pool is not None:
            pool.close()
            pool.join()
            pool = None
    finally:
        bar.close()
        if pool is not None:  # stopped early or failed: do not leave workers running
            pool.terminate()
            pool.join()


def generate_dataset(out: str | os.PathLike, n: int, seed: int = 0, n_views: int = 6,
                     size: int = 128, options: SamplerOptions = SamplerOptions(),
                     workers: int = 2, progress: bool = True,
                     overwrite: bool = False) -> list[Record]:
    """Generate ``n`` scenes and write them as a §6 dataset at ``out`` (atomically).

    The workers write each scene's PNGs into a hidden folder beside ``out``, which becomes
    ``out`` once the manifest is written (``dataset_io.partial_folder``). ``info.json`` beside
    the manifest records the arguments, so a set can be made again. Returns the records written.
    See :func:`generate`; raises DatasetError for a target that must not be replaced (as
    :func:`grasp_demo.data.dataset_io.write_dataset` does).
    """
    check_args(n, seed, n_views, size, options, workers)
    info = {"generator": f"grasp_demo {__version__}", "n": n, "seed": seed, "views": n_views,
            "size": size, "options": {k: (list(v) if isinstance(v, tuple) else v)
                                      for k, v in asdict(options).items()}}
    with partial_folder(out, overwrite) as tmp:
        job = partial(_make_written, seed, n_views, size, options, str(tmp))
        # closing(): on an error or interrupt the workers stop before the folder is removed
        with closing(_run(job, n, workers, progress)) as written:
            records = list(written)
        write_manifest(tmp, records, info)
    return records
