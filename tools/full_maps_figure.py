"""docs/images/full_maps.png: the diffuse albedo of a polarized and a full fit of the same capture,
the ground truth, and each fit's error, cropped to the face (docs/fit.md, "The full model").

    PYTHONPATH=. python tools/full_maps_figure.py CAPTURE POLARIZED_MAPS FULL_MAPS OUT.png
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from facelight_addon.bench import fit as bf  # noqa: E402
from facelight_addon.io.capture import load_capture  # noqa: E402


def main(argv):
    cap_path, pol, full, out = argv
    cap = load_capture(cap_path)
    gt = bf.read_gt(cap)
    maps = {k: bf.read_maps(Path(p)) for k, p in (("polarized", pol), ("full", full))}
    R = maps["full"]["diffuse"].shape[0]
    g, _ = bf.area_average(gt["diffuse"][..., :3], R)
    op = bf.openness_image(cap, R)
    mask = maps["full"]["mask"] if maps["full"]["mask"].ndim == 2 else maps["full"]["mask"][..., 0]
    rows, cols = np.nonzero(mask > 0.5)
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    crop = (slice(r0, r1), slice(c0, c1))
    enc = lambda a: np.clip(a, 0, 1) ** (1 / 2.2)  # noqa: E731
    fig, ax = plt.subplots(1, 5, figsize=(20, 4.6))
    ax[0].imshow(enc(g[crop]))
    ax[0].set_title("ground-truth albedo\n(area-averaged)")
    for k, name in ((1, "polarized"), (2, "full")):
        ax[k].imshow(enc(maps[name]["diffuse"][..., :3][crop]))
        ax[k].set_title(f"{name} albedo\n({R}²)")
    for k, name in ((3, "polarized"), (4, "full")):
        err = (maps[name]["diffuse"][..., :3] - g).mean(axis=2)
        err = np.where(mask > 0.5, err, np.nan)
        im = ax[k].imshow(err[crop], cmap="RdBu_r", vmin=-0.08, vmax=0.08)
        ax[k].contour(op[crop], levels=[0.8], colors="k", linewidths=0.5)
        sel = (mask > 0.5) & (op < 0.8)
        ax[k].set_title(f"{name} − truth\n(concave RMSE {np.sqrt(np.nanmean(((maps[name]['diffuse'][..., :3] - g)[sel]) ** 2)):.4f})")
    fig.colorbar(im, ax=ax[3:], fraction=0.025, label="albedo error (mean over RGB); contour: openness 0.8")
    for a in ax:
        a.set_xticks([])
        a.set_yticks([])
    fig.suptitle(f"{cap.root.name}: diffuse albedo, polarized against full (texture-space indirect light)", fontsize=10)
    fig.savefig(out, dpi=90, bbox_inches="tight")
    print(f"wrote {out}")


if __name__ == "__main__":
    main(sys.argv[1:])
