"""Contact sheet of GraspWorld scenes: one row per scene (all six views), labelled.

    python docs/make_contact_sheet.py [--out docs/contact_sheet.png] [--rows 14] [--seed 3]
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from PIL import Image  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from grasp_demo.world.labeler import canonical  # noqa: E402
from grasp_demo.world.render import render_views  # noqa: E402
from grasp_demo.world.sampler import SamplerOptions, sample_scene  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/contact_sheet.png")
    ap.add_argument("--rows", type=int, default=8)
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    opts = SamplerOptions(balanced=True, margins=True, jitter=True)
    fig, axes = plt.subplots(args.rows, 6, figsize=(9, 1.6 * args.rows))
    for i in range(args.rows):
        s = sample_scene(args.seed, i, opts)
        views = render_views(s, 6, 128, jitter=True)
        for k, ax in enumerate(axes[i]):
            ax.imshow(views[k], cmap="gray", vmin=0, vmax=255)
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(f"view {k} ({60 * k}°)", fontsize=8)
        g = "none" if s.g is None else f"{s.g:.2f}"
        axes[i][0].set_ylabel(f"{s.shape}\n{canonical(s.dims)}", fontsize=7)
        axes[i][5].yaxis.set_label_position("right")
        axes[i][5].set_ylabel(f"w {s.w:.3f} l {s.l:.3f}\nh {s.h:.3f}\ne {s.e:.2f} g {g}",
                              fontsize=6)
    fig.tight_layout(pad=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=72)
    Image.open(buf).convert("L").save(args.out, optimize=True)  # gray: a third of the bytes
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
