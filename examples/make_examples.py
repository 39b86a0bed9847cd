"""Make ``examples/``: one small spec-format dataset per strategy, each a single scene.

Run from the repository root::

    python examples/make_examples.py

It runs the CLI, exactly::

    python -m grasp_demo generate --out <tmp> --n 70 --seed 7 --balanced --margins --quiet

then, for each of the seven strategies, keeps the first scene whose canonical strategy it is and
whose drawn label is that strategy too, and writes it to ``examples/<strategy>/`` (lower case:
``top``, ``pinch``, ``side``, ``edge``, ``wall``, ``flip``, ``fail``), replacing earlier examples.
The scenes are outside the §4 margins, so each example is clearly what it says.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from grasp_demo.data.dataset_io import load_views, read_manifest, write_dataset  # noqa: E402
from grasp_demo.spec import STRATEGIES, STRATEGY_ORDER  # noqa: E402
from grasp_demo.world.labeler import Dims, canonical  # noqa: E402

GENERATE = ["generate", "--n", "70", "--seed", "7", "--balanced", "--margins", "--quiet"]


def main(argv: list[str] | None = None) -> int:
    argparse.ArgumentParser(description=__doc__.split("\n\n")[0]).parse_args(argv)  # --help
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "pool"
        subprocess.run([sys.executable, "-m", "grasp_demo", *GENERATE, "--out", str(src)],
                       cwd=ROOT, check=True)
        records = read_manifest(src)
        for name in STRATEGY_ORDER:
            pick = next((r for r in records
                         if canonical(Dims(**{k: r.scene[k] for k in "wlheg"})) == name
                         and tuple(r.label) == STRATEGIES[name]), None)
            if pick is None:
                print(f"no scene for {name} in the pool; enlarge --n", file=sys.stderr)
                return 1
            out = ROOT / "examples" / name.lower()
            write_dataset(out, [(pick, load_views(src, pick))], overwrite=True)
            print(f"{name:5s} -> {out.relative_to(ROOT)}  ({pick.id}, {pick.scene['shape']}, "
                  f"valid: {', '.join(pick.valid)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
