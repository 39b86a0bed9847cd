"""``python -m grasp_demo``: generate datasets; train, evaluate, predict with and compare models.

``generate`` lives here. ``train``, ``evaluate``, ``predict`` and ``compare`` live in
``grasp_demo.commands.train``, ``.evaluate``, ``.predict`` and ``.compare``,
each exposing ``add_arguments(parser)`` and ``main(args) -> int``; a module is imported only when
its command runs (or its ``--help`` is asked for), so a missing or slow one never gets in the way
of the others.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from types import ModuleType

PROG = "python -m grasp_demo"

# Commands implemented in other modules: name -> (module, one-line help).
LAZY_COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("grasp_demo.commands.train", "train a grasp-strategy model on a dataset"),
    "evaluate": ("grasp_demo.commands.evaluate",
                 "score a trained model on a labelled dataset (§5 metrics)"),
    "predict": ("grasp_demo.commands.predict", "predict the grasp strategy for a scene's views"),
    "compare": ("grasp_demo.commands.compare",
                "compare two models scene by scene (paired sign test)"),
    "calibrate-ood": ("grasp_demo.commands.calibrate_ood",
                      "store the out-of-distribution score's statistics in a checkpoint"),
    "add-user": ("grasp_demo.commands.add_user",
                 "add a user (hashed password) to the app's users file"),
}


class CommandUnavailable(Exception):
    """A command whose module is missing or does not offer add_arguments/main."""


def _int_in(lo: int, hi: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer in [lo, hi] (hi None: no upper bound)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < lo or (hi is not None and value > hi):
            bound = f"from {lo} to {hi}" if hi is not None else f"at least {lo}"
            raise argparse.ArgumentTypeError(f"must be {bound}, got {value}")
        return value
    return parse


def _facets(text: str) -> int:
    """An argparse type for --facets: 0, or a segment count the generator accepts."""
    from .data import generate as gen

    value = _int_in(0)(text)
    try:
        gen.check_facets(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return value


def _add_generate(sub: argparse._SubParsersAction) -> None:
    from .data import generate as gen
    from .spec import STRATEGY_ORDER
    from .world.sampler import parse_strategies
    from .world.shapes import FAMILIES, OPT_IN

    p = sub.add_parser(
        "generate", help="generate a labelled dataset of rendered scenes (spec §6 format)",
        description="Sample scenes, render their views and draw their labels; write manifest.jsonl "
                    "and PNGs to --out. The same arguments give byte-identical output, whatever "
                    "--workers.")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset folder to create")
    p.add_argument("--n", required=True, type=_int_in(1), metavar="N", help="number of scenes")
    p.add_argument("--views", type=_int_in(1, gen.MAX_VIEWS), default=6, metavar="V",
                   help=f"views per scene, 1..{gen.MAX_VIEWS} (default 6)")
    p.add_argument("--size", type=_int_in(gen.MIN_SIZE, gen.MAX_SIZE), default=128, metavar="S",
                   help=f"view size in pixels, {gen.MIN_SIZE}..{gen.MAX_SIZE} (default 128)")
    p.add_argument("--seed", type=_int_in(0), default=0, metavar="K", help="seed (default 0)")
    p.add_argument("--balanced", action="store_true",
                   help="balance canonical strategies (each of the seven at least 8%%)")
    p.add_argument("--margins", action="store_true",
                   help="leave out scenes in the evaluation margins of §4")
    p.add_argument("--families", metavar="a,b,...",
                   help="shape families to use, comma-separated (default: "
                        + ", ".join(FAMILIES) + "; opt-in, drawn only when named: "
                        + ", ".join(OPT_IN) + ")")
    p.add_argument("--jitter", action="store_true", help="jitter the cameras as §3 allows")
    p.add_argument("--near", type=float, default=0.0, metavar="P",
                   help="draw this share of the scenes (0..1) again until they lie within "
                        "--near-band of a threshold that decides their label (a training-set "
                        "option; default 0)")
    p.add_argument("--near-band", type=float, default=0.3, metavar="B",
                   help="relative distance to a threshold counted as near (default 0.3)")
    p.add_argument("--near-strategies", type=parse_strategies, metavar="A,B,...",
                   help="apply --near only to scenes of these canonical strategies, "
                        "comma-separated (default all): " + ", ".join(STRATEGY_ORDER))
    p.add_argument("--supersample", type=_int_in(1, 4), default=1, metavar="K",
                   help="renderer variant: K x K rays a pixel, averaged (antialiased edges; "
                        "default 1). The scenes and labels do not change, only their views")
    p.add_argument("--object-texture", action="store_true",
                   help="renderer variant: the faint texture on the object too (default: on "
                        "the table, wall and floor only)")
    p.add_argument("--facets", type=_facets, default=0, metavar="K",
                   help="renderer variant: curved surfaces drawn as flat-shaded meshes of K "
                        f"segments around (a multiple of 4, {gen.MIN_FACETS}..{gen.MAX_FACETS}), "
                        "as a mesh renderer would (default 0: exact surfaces). The scenes, "
                        "their dimensions and labels do not change, only their views")
    p.add_argument("--hard-appearance", action="store_true",
                   help="every scene at the hardest corner of the spec's appearance bounds: "
                        "noise 0.03, blur 1 px, ambient 0.5, object albedo 0.15 from the table's "
                        "(the scenes' geometry and labels do not change)")
    p.add_argument("--hard-appearance-share", type=float, default=0.0, metavar="P",
                   help="draw the noise, blur, ambient light and object contrast of this share "
                        "of the scenes (0..1) from the hard quarter of their ranges (a "
                        "training-set option; default 0)")
    p.add_argument("--workers", type=_int_in(1, gen.MAX_WORKERS), default=2, metavar="W",
                   help="worker processes (default 2); the output does not depend on it")
    p.add_argument("--overwrite", action="store_true",
                   help="replace --out if it already holds a dataset")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_generate, parser=p)


def _parse_families(text: str | None, parser: argparse.ArgumentParser) -> tuple[str, ...] | None:
    """``a,b`` -> ("a", "b"), checked against the known families (order kept, repeats dropped)."""
    from .world.sampler import family_names

    if text is None:
        return None
    names = tuple(dict.fromkeys(s.strip() for s in text.split(",") if s.strip()))
    known = family_names()
    unknown = [f for f in names if f not in known]
    if not names:
        parser.error(f"argument --families: no family given; choose from: {', '.join(known)}")
    if unknown:
        parser.error(f"argument --families: unknown famil{'y' if len(unknown) == 1 else 'ies'} "
                     f"{', '.join(unknown)}; choose from: {', '.join(known)}")
    return names


def _run_generate(args: argparse.Namespace) -> int:
    from .data.dataset_io import DatasetError
    from .data.generate import generate_dataset
    from .world.sampler import SamplerOptions

    options = SamplerOptions(balanced=args.balanced, margins=args.margins,
                             families=_parse_families(args.families, args.parser),
                             jitter=args.jitter, near=args.near, near_band=args.near_band,
                             near_strategies=args.near_strategies,
                             supersample=args.supersample, object_texture=args.object_texture,
                             facets=args.facets, hard_appearance=args.hard_appearance,
                             hard_share=args.hard_appearance_share)
    try:
        records = generate_dataset(args.out, args.n, seed=args.seed, n_views=args.views,
                                   size=args.size, options=options, workers=args.workers,
                                   progress=not args.quiet, overwrite=args.overwrite)
    except (DatasetError, ValueError) as exc:
        print(f"{PROG} generate: error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {len(records)} scenes to {args.out}", file=sys.stderr)
    return 0


def _load_command(name: str) -> ModuleType:
    """Import the module of a lazy command; CommandUnavailable if it is missing or incomplete."""
    module_name = LAZY_COMMANDS[name][0]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name != module_name:  # the module exists but something it imports does not
            raise
        raise CommandUnavailable(f"command {name!r} is not available: {module_name} does not "
                                 "exist in this version of grasp_demo") from None
    missing = [f for f in ("add_arguments", "main") if not callable(getattr(module, f, None))]
    if missing:
        raise CommandUnavailable(f"command {name!r} is not available: {module_name} does not "
                                 f"define {' and '.join(missing)}()")
    return module


def _command_in(argv: Sequence[str]) -> str | None:
    """The command named in argv (the first argument that is not an option), if any."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """The top-level parser; the lazy command named in ``argv`` (if any) gets its full arguments.

    Raises:
        CommandUnavailable: when argv names a lazy command whose module is missing.
    """
    parser = argparse.ArgumentParser(
        prog=PROG, description="GraspWorld: multi-view grasp-strategy prediction for a soft hand.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_generate(sub)
    wanted = _command_in(argv)
    for name, (_, help_text) in LAZY_COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == wanted:
            module = _load_command(name)
            module.add_arguments(p)
            p.set_defaults(func=module.main)
    return parser


def _exit_code(exc: SystemExit) -> int:
    if exc.code is None or isinstance(exc.code, int):
        return int(exc.code or 0)
    print(exc.code, file=sys.stderr)  # sys.exit("message") means: print it, status 1
    return 1


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 failed, 2 bad arguments)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        parser = build_parser(argv)
    except CommandUnavailable as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse exits on --help (0) and on bad arguments (2)
        return _exit_code(exc)
    before = _on_sigterm()
    try:
        status = args.func(args)
    except SystemExit as exc:  # a command's own parser.error() or sys.exit()
        return _exit_code(exc)
    except KeyboardInterrupt as exc:
        print(f"{PROG}: {'terminated' if isinstance(exc, Terminated) else 'interrupted'}",
              file=sys.stderr)
        return 143 if isinstance(exc, Terminated) else 130
    finally:
        if before is not None:
            signal.signal(signal.SIGTERM, before)
    return int(status or 0)


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, ``timeout``): a command stops as at Ctrl-C, cleaning up what it began
    (a dataset's hidden partial folder, worker processes) instead of dying mid-write."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


def _on_sigterm():
    """Route SIGTERM to ``Terminated`` while a command runs (main thread only); returns the
    handler to restore, or None where none was installed."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, _raise_terminated)
