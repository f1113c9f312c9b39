"""Render the README's picture: the PneuNet soft actuator bent by the demo's closed-form
deformation, over a faint ghost of its rest shape, with the splat renderer's CPU backend.

    PYTHONPATH=plugins/renderer_splat python docs/make_readme_figure.py [--out docs/images/demo.png]

Deterministic (seeded sampling, fixed camera): rerunning it gives the same image.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from tactoflow_renderer_splat import Camera, render
from tactoflow_renderer_splat.bend import bend, bend_frame, shade
from tactoflow_renderer_splat.png import encode_png, to_rgb8
from tactoflow_renderer_splat.sh import C0
from tactoflow_renderer_splat.stage import load_object

ROOT = Path(__file__).resolve().parent.parent
ROBOT = ROOT.parent / "shared" / "assets" / "robots" / "pneunet_bending.stl"
LIGHT = np.array([0.35, -0.8, 0.9])  # towards the key light, world frame


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "images" / "demo.png")
    ap.add_argument("--mesh", type=Path, default=ROBOT, help="robot mesh (default: the PneuNet actuator)")
    ap.add_argument("--count", type=int, default=150_000, help="Gaussians sampled on and in the mesh")
    ap.add_argument("--bend", type=float, default=110.0, help="tip angle (deg)")
    ap.add_argument("--size", default="1600x1000", help="WIDTHxHEIGHT")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))

    g = load_object(str(args.mesh), "auto", count=args.count, color=(0.86, 0.47, 0.27),
                    interior_fraction=0.0)  # a picture needs the surface only
    g = g.with_means(g.means - 0.5 * (g.means.min(0) + g.means.max(0)))
    base_rgb = np.clip(0.5 + C0 * g.sh[:, 0].astype(np.float64), 0, 1)  # [N, 3]
    frame = bend_frame(g.means)
    bent = shade(bend(g, frame, args.bend), base_rgb, LIGHT, 0.75)
    rest = shade(g, np.full_like(base_rgb, 0.62), LIGHT, 0.5)

    both = np.concatenate([bent.means, rest.means])
    centre = 0.5 * (both.min(0) + both.max(0))
    cam = Camera.orbit(azimuth_deg=-62, elevation_deg=18, distance=195, target=centre, width=w, height=h,
                       fov_y_deg=40, exposure=0.25)
    fg = render(bent, cam, "cpu")
    ghost = render(rest, cam, "cpu")

    # a soft studio backdrop: light at the top, a little darker towards the floor
    t = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None, None]  # [H, 1, 1]
    top, bottom = np.float32([0.97, 0.975, 0.985]), np.float32([0.82, 0.84, 0.88])
    backdrop = np.broadcast_to((1 - t) * top + t * bottom, (h, w, 3))
    ghost_a = 0.35 * ghost.alpha[..., None]  # the rest shape, see-through
    img = ghost_a * ghost.rgb / np.maximum(ghost.alpha[..., None], 1e-6) + (1 - ghost_a) * backdrop
    img = fg.rgb + (1 - fg.alpha[..., None]) * img  # fg.rgb is premultiplied on a black background

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_bytes(encode_png(to_rgb8(img), level=9))
    print(f"wrote {args.out} ({w}x{h}, {g.n} Gaussians, bend {args.bend:g} deg)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
