"""Contact sheet of the opt-in shape families: one row per family, six of its scenes (a balanced
set's first six), each titled with its canonical strategy, footprint fill and variant.

By default each scene is seen from closer than §3's cameras (a camera at 2.2 times the object's
length, at least 0.2 away), so that small objects show their shape; ``--as-seen`` draws the
view the model sees instead (§3's camera ``--view``, with jitter).

    python docs/make_families_sheet.py [--out docs/families.png] [--seed 20001] [--as-seen]
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from grasp_demo.world.camera import look_at_camera  # noqa: E402
from grasp_demo.world.labeler import canonical  # noqa: E402
from grasp_demo.world.render import render_views  # noqa: E402
from grasp_demo.world.sampler import SamplerOptions, sample_scene  # noqa: E402
from grasp_demo.world.shapes import OPT_IN, footprint_fill  # noqa: E402

COLUMNS = 6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/families.png")
    ap.add_argument("--seed", type=int, default=20001)
    ap.add_argument("--view", type=int, default=1, help="which of the 6 views to show (0..5)")
    ap.add_argument("--size", type=int, default=160, help="view size in pixels")
    ap.add_argument("--as-seen", action="store_true", help="§3's cameras, not close-ups")
    args = ap.parse_args()
    names = list(OPT_IN)
    fig, axes = plt.subplots(len(names), COLUMNS, figsize=(1.5 * COLUMNS, 1.8 * len(names)))
    for r, name in enumerate(names):
        # balanced: the six scenes of a row run through six of the seven strategies
        opts = SamplerOptions(balanced=True, margins=True, jitter=True, families=(name,))
        for c, ax in enumerate(axes[r]):
            s = sample_scene(args.seed, c, opts)
            if args.as_seen:
                img = render_views(s, 6, args.size, jitter=True)[args.view]
            else:
                cam = look_at_camera(60.0 * args.view - 25, args.size, 40.0,
                                     max(0.2, 2.2 * s.l), np.array([0.0, 0.0, s.h / 3]))
                img = render_views(s, cameras=[cam])[0]
            ax.imshow(img, cmap="gray", vmin=0, vmax=255)
            ax.set_xticks([])
            ax.set_yticks([])
            variant = next((str(v) for k, v in s.params.items() if k == "kind"), "")
            ax.set_title(f"{canonical(s.dims)} fill {footprint_fill(s.shape, s.params):.2f}"
                         f"\n{variant}", fontsize=6, pad=2)
        axes[r][0].set_ylabel(name, fontsize=8)
    fig.tight_layout(pad=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=80)
    Image.open(buf).convert("L").save(args.out, optimize=True)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
