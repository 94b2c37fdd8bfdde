"""Draw the figures of docs/concepts.md.

Usage (from the repository root)::

    python docs/make_figures.py            # writes docs/figures/geometry.png

Every number comes from ``defectfix.optics.DisplayGeometry.prototype()``; the rays are traced
with the same thin-lens rule the projection builder uses (``defectfix/projection.py``):
a ray u -> q is followed to the lens plane, bent by ``slope' = slope - (x - x_lens) / f`` and
continued d_l to the display.
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse, Rectangle  # noqa: E402

HERE = Path(__file__).resolve().parent
try:
    from defectfix.optics import DisplayGeometry
except ImportError:  # not installed: use the checkout
    sys.path.insert(0, str(HERE.parent))
    from defectfix.optics import DisplayGeometry

OUT = HERE / "figures"

# The focus point q of the drawing: direction tan(theta) from the pupil centre, on the plane the
# eye is accommodated on (the default d_a = d_v, the virtual image of the display).
Q_TAN = 0.15
# Lenses (index k, centre k * w_l) whose rays are drawn; two pupil samples through each.
RAY_LENSES = (3, 4, 5)
LENS_COLOURS = {3: "tab:blue", 4: "tab:green", 5: "tab:purple"}
CHIEF_LENS = 4
CHIEF = "tab:red"


def trace(g: DisplayGeometry, u: float, q: float, d_a: float):
    """One ray from pupil point u to focus point q (1-D, y = 0): lens hit, lens centre, display hit."""
    slope = (q - u) / d_a
    x_lens = u + slope * g.eye_relief_mm
    k = g.lens_index(np.array([[x_lens, 0.0]]), plane="lens")
    centre = float(g.lens_center(k)[0, 0])
    x_display = x_lens + (slope - (x_lens - centre) / g.microlens_focal_length_mm) * g.microlens_gap_mm
    return x_lens, centre, x_display


def pupil_samples_for(g: DisplayGeometry, q: float, d_a: float, lens: int, count: int = 2):
    """Pupil points whose ray to q crosses lens ``lens`` (away from its aperture edges)."""
    d_e, w_l = g.eye_relief_mm, g.microlens_pitch_mm
    x_lens = lens * w_l + np.linspace(-0.25, 0.25, count) * w_l
    # x_lens = u + (q - u) d_e / d_a  =>  u = (x_lens - q d_e / d_a) / (1 - d_e / d_a)
    u = (x_lens - q * d_e / d_a) / (1 - d_e / d_a)
    assert np.all(np.abs(u) <= 0.5 * g.pupil_diameter_mm), "pick other lenses: ray misses the pupil"
    return u


def dim(ax, a, b, at, text, *, axis="z", side=1, fs=8, colour="0.25", offset=0.0, **kw):
    """A dimension arrow between a and b (along z at x = at, or along x at z = at) with a label."""
    style = dict(arrowstyle="<->", color=colour, lw=0.8, shrinkA=0, shrinkB=0)
    if axis == "z":
        ax.annotate("", (a, at), (b, at), arrowprops=style)
        ax.text(0.5 * (a + b) + offset, at + side * 0.01, text, ha="center",
                va="bottom" if side > 0 else "top", fontsize=fs, color=colour, **kw)
    else:
        ax.annotate("", (at, a), (at, b), arrowprops=style)
        ax.text(at + side * 0.01 + offset, 0.5 * (a + b), text, ha="left" if side > 0 else "right",
                va="center", fontsize=fs, color=colour, **kw)


def draw_lenses(ax, g, ks, width, colour="0.35"):
    for k in ks:
        c = k * g.microlens_pitch_mm
        ax.add_patch(Ellipse((g.eye_relief_mm, c), width, 0.96 * g.microlens_pitch_mm,
                             facecolor="#d8e8f5", edgecolor=colour, lw=0.7, zorder=2))


def draw_display(ax, g, thickness, lo=None, hi=None):
    z = g.eye_relief_mm + g.microlens_gap_mm
    half = 0.5 * g.display_width_mm
    lo = -half if lo is None else max(lo, -half)
    hi = half if hi is None else min(hi, half)
    ax.add_patch(Rectangle((z, lo), thickness, hi - lo, facecolor="0.55", edgecolor="0.2",
                           lw=0.6, zorder=2))
    return z


def geometry_figure(g: DisplayGeometry, path: Path) -> None:
    d_e, d_l, f = g.eye_relief_mm, g.microlens_gap_mm, g.microlens_focal_length_mm
    w_l, pupil = g.microlens_pitch_mm, g.pupil_diameter_mm
    z_disp = d_e + d_l
    d_v = g.screen_distance
    d_a = d_v  # default accommodation of build_projection
    pitch = g.elemental_image_pitch_mm
    eye_box = g.eye_box_mm
    half_w = 0.5 * g.display_width_mm
    w_v = g.screen_size[0]
    q = Q_TAN * d_a
    fov = g.field_of_view_deg[0]

    rays = {k: [(u, *trace(g, u, q, d_a)) for u in pupil_samples_for(g, q, d_a, k)] for k in RAY_LENSES}
    chief_pixel = float(np.mean([r[3] for r in rays[CHIEF_LENS]]))
    chief_lens = CHIEF_LENS * w_l
    chief_slope = (chief_pixel - chief_lens) / d_l
    x_v = chief_lens + (d_v - d_e) / d_l * (chief_pixel - chief_lens) - g.screen_offset_mm[0]  # eq. S.1

    fig = plt.figure(figsize=(11.0, 8.4))
    grid = fig.add_gridspec(2, 2, width_ratios=[1.5, 1.0], height_ratios=[1.0, 1.0],
                            hspace=0.22, wspace=0.10, left=0.055, right=0.985, top=0.93, bottom=0.065)
    ax_a = fig.add_subplot(grid[0, 0])
    ax_b = fig.add_subplot(grid[0, 1])
    ax_c = fig.add_subplot(grid[1, :])

    # ---------------------------------------------------------------- (a) eye, lenses, display
    ax = ax_a
    ax.set_title("(a) eye, microlens array and display (to scale)", fontsize=10, loc="left")
    ax.axhline(0, color="0.6", lw=0.6, ls="-.", zorder=0)
    ax.text(15, -0.45, "optical axis", fontsize=7, color="0.45", va="top")
    ax.plot([0, 0], [-0.5 * pupil, 0.5 * pupil], color="k", lw=3.5, solid_capstyle="butt", zorder=3)
    ax.text(0.5, -0.5 * pupil - 0.25, f"pupil ⌀ {pupil:g} mm", fontsize=8, va="top")
    ax.plot([-1.4, -1.4], [-0.5 * eye_box, 0.5 * eye_box], color="tab:orange", lw=1.2)
    for s in (-1, 1):
        ax.plot([-1.7, -1.1], [s * 0.5 * eye_box] * 2, color="tab:orange", lw=1.2)
    ax.text(-1.8, 0.5 * eye_box + 0.3, f"eye box\n$w_l d_e/d_l$ = {eye_box:.2f} mm", fontsize=8,
            color="tab:orange", ha="left", va="bottom")
    n_lens = int(np.floor(half_w / w_l + 0.5))
    draw_lenses(ax, g, range(-n_lens, n_lens + 1), 0.55)
    draw_display(ax, g, 0.35)
    ax.text(d_e, half_w + 1.05, "microlens array\n$z = d_e$", ha="center", fontsize=8)
    ax.text(z_disp + 0.6, half_w + 1.05, "display\n$z = d_e + d_l$", ha="left", fontsize=8)
    # pupil-centred elemental image boundaries: pupil centre -> lens edges -> display
    for k in range(-n_lens, n_lens):
        edge = (k + 0.5) * w_l
        ax.plot([0, z_disp], [0, edge * z_disp / d_e], color="0.75", lw=0.4, ls=":", zorder=1)
    for k, bundle in rays.items():
        for u, x_lens, centre, x_disp in bundle:
            ax.plot([0, d_e, z_disp], [u, x_lens, x_disp], color=LENS_COLOURS[k], lw=0.9, zorder=4)
    ax.annotate(f"towards q on the focus plane\n$d_a = d_v$ = {d_a:.0f} mm, tan θ = {Q_TAN}",
                xy=(14, Q_TAN * 14 + 0.1), xytext=(6.0, 6.6), fontsize=8,
                arrowprops=dict(arrowstyle="->", color="0.3", lw=0.7))
    dim(ax, 0, d_e, -8.3, f"$d_e$ = {d_e:g} mm (eye relief)", side=1)
    dim(ax, d_e, z_disp, -9.3, "")
    ax.text(z_disp + 0.6, -9.3, f"$d_l$ = {d_l:g} mm", fontsize=8, color="0.25", va="center")
    dim(ax, -half_w, half_w, z_disp + 1.3, "", axis="x")
    ax.text(z_disp + 1.6, -3.0, f"$w_s$ = {g.display_width_mm:g} mm", rotation=90, fontsize=8,
            color="0.25", va="center")
    zoom = (24.6, 1.35, 30.7 - 24.6, 6.9 - 1.35)
    ax.add_patch(Rectangle(zoom[:2], zoom[2], zoom[3], fill=False, ec="0.3", lw=0.8, ls="--", zorder=5))
    ax.text(zoom[0] - 0.2, zoom[1] + zoom[3] + 0.15, "(b)", fontsize=8, ha="right", color="0.3")
    ax.set_xlim(-4.0, 35.5)
    ax.set_ylim(-10.6, 10.6)
    ax.set_aspect("equal")
    ax.set_xlabel("z (mm), from the pupil", fontsize=8)
    ax.set_ylabel("x (mm)", fontsize=8)
    ax.tick_params(labelsize=7)

    # ---------------------------------------------------------------- (b) close-up of the gap
    ax = ax_b
    ax.set_title("(b) close-up: refraction, elemental images, eq. S.1", fontsize=10, loc="left")
    x0, x1 = zoom[1], zoom[1] + zoom[3]
    draw_lenses(ax, g, range(1, 8), 0.32)
    draw_display(ax, g, 0.12, x0, x1)
    for k in range(1, 7):  # elemental image boundaries and their construction lines
        b = (k + 0.5) * pitch
        if x0 < b < x1:
            ax.plot([z_disp, z_disp + 0.28], [b, b], color="k", lw=0.8)
        e = (k + 0.5) * w_l
        ax.plot([zoom[0], z_disp], [e * zoom[0] / d_e, e * z_disp / d_e], color="0.6", lw=0.6, ls=":")
        if x0 < e < x1:
            ax.plot([d_e - 0.22, d_e + 0.22], [e, e], color="0.35", lw=0.6)
    for k, bundle in rays.items():
        for u, x_lens, centre, x_disp in bundle:
            z_start = zoom[0]
            x_start = u + (x_lens - u) * z_start / d_e
            ax.plot([z_start, d_e, z_disp], [x_start, x_lens, x_disp], color=LENS_COLOURS[k], lw=1.0)
        ax.plot([z_disp], [bundle[0][3]], "o", ms=4, color=LENS_COLOURS[k], mec="k", mew=0.5, zorder=6)
    # the chief ray of eq. S.1: pixel -> lens centre (real), and beyond the display (virtual)
    zz = np.array([zoom[0], z_disp])
    ax.plot(zz, chief_lens + chief_slope * (zz - d_e), color=CHIEF, lw=1.1, zorder=5)
    zz = np.array([z_disp, zoom[0] + zoom[2]])
    ax.plot(zz, chief_lens + chief_slope * (zz - d_e), color=CHIEF, lw=1.1, ls="--", zorder=5)
    ax.plot([d_e], [chief_lens], "+", color=CHIEF, ms=7, mew=1.2, zorder=6)
    ax.annotate("lens centre $x_l$", (d_e, chief_lens), (25.05, 4.78), fontsize=8, color=CHIEF,
                arrowprops=dict(arrowstyle="-", color=CHIEF, lw=0.6))
    ax.annotate("pixel $x_s$", (z_disp, chief_pixel), (27.45, 5.2), fontsize=8, color=CHIEF,
                arrowprops=dict(arrowstyle="-", color=CHIEF, lw=0.6))
    ax.text(26.8, 6.3, "red: chief ray of eq. S.1;\ndashed beyond the display\n(virtual), on to $x_v$ in (c)",
            fontsize=7.5, color=CHIEF, va="top")
    ax.text(27.0, 2.2, "● pixels that feed q,\n   one per lens", fontsize=7.5, va="bottom")
    ax.text(26.6, 1.42, "dotted: pupil centre → lens edges\n→ elemental image edges", fontsize=7,
            color="0.4", va="bottom")
    dim(ax, 1.5 * w_l, 2.5 * w_l, 25.35, "$w_l$ =\n" + f"{w_l:g} mm", axis="x", side=-1, offset=-0.03)
    dim(ax, 2.5 * pitch, 3.5 * pitch, z_disp + 0.38, "$\\Delta w_s$ =\n" + f"{pitch:.3f} mm",
        axis="x", side=1, offset=0.03)
    dim(ax, d_e, z_disp, 6.72, "")
    ax.text(0.5 * (d_e + z_disp), 6.66, f"$d_l$ = {d_l:g} mm  ($f$ = {f:g} mm)", fontsize=7.5,
            color="0.25", ha="center", va="top")
    ax.set_xlim(zoom[0], zoom[0] + zoom[2])
    ax.set_ylim(x0, x1)
    ax.set_aspect("equal")
    ax.set_xlabel("z (mm)", fontsize=8)
    ax.tick_params(labelsize=7)

    # ---------------------------------------------------------------- (c) the virtual screen
    ax = ax_c
    ax.set_title("(c) zoomed out: the virtual screen at $d_v$ (x and z not to the same scale)",
                 fontsize=10, loc="left")
    ax.axhline(0, color="0.6", lw=0.6, ls="-.", zorder=0)
    t = g.field_of_view_tan[0]
    for s in (-1, 1):
        ax.plot([0, d_v], [0, s * t * d_v], color="0.6", lw=0.7, ls="--")
    ax.text(300, -38, f"field of view {fov:.1f}° = $2\\,\\mathrm{{atan}}(w_s / 2(d_e+d_l))$",
            fontsize=8, color="0.35", ha="center", va="center")
    ax.plot([0, 0], [-0.5 * pupil, 0.5 * pupil], color="k", lw=3.5, solid_capstyle="butt")
    ax.text(-6, -9, "pupil", fontsize=8, ha="right", va="top")
    ax.add_patch(Rectangle((d_e, -half_w), d_l, 2 * half_w, facecolor="0.55", edgecolor="0.2", lw=0.6))
    ax.annotate("eyepiece (panel a):\nlenses at $d_e$, display at $d_e + d_l$", (z_disp, half_w),
                (45, 62), fontsize=8, arrowprops=dict(arrowstyle="-", color="0.3", lw=0.6))
    # pupil cone to q, and the chief rays of the feeding pixels (virtual beyond the display)
    for u in (-0.5 * pupil, 0.5 * pupil):
        ax.plot([0, d_a], [u, q], color="0.45", lw=0.5)
    for k in RAY_LENSES:
        c = k * w_l
        x_s = rays[k][0][3]
        slope = (x_s - c) / d_l
        ax.plot([z_disp, d_v], [x_s, c + slope * (d_v - d_e)], color=LENS_COLOURS[k], lw=0.8, ls="--")
    ax.plot([d_v, d_v], [-0.5 * w_v, 0.5 * w_v], color="0.15", lw=2.5)
    ax.plot([d_v], [x_v], "o", color=CHIEF, ms=5, zorder=6)
    ax.annotate(f"q = $x_v$ = {x_v:.1f} mm (eq. S.1):\nthe chief rays of the pixels that\n"
                "feed q meet here (dashed: virtual)", (d_v, x_v), (375, 30), fontsize=8,
                color=CHIEF, va="center", arrowprops=dict(arrowstyle="->", color=CHIEF, lw=0.7))
    ax.text(d_v + 6, -0.5 * w_v + 8,
            f"virtual screen = virtual image\nof the display, $w_v$ = {w_v:.1f} mm,\n"
            f"centre $o_v$ = ({g.screen_offset_mm[0]:g}, {g.screen_offset_mm[1]:g});\n"
            f"one pixel appears as $M p$ = {g.magnification * g.pixel_pitch_mm[0]:.2f} mm",
            fontsize=8, va="bottom")
    dim(ax, 0, d_v, -118, f"$d_v = d_e + s_v$ = {d_v:.1f} mm  ({1000 / d_v:.2f} D)", side=1)
    dim(ax, d_e, d_v, -150, f"$s_v = f d_l / (f - d_l)$ = {g.virtual_image_offset_mm:.1f} mm,"
        f"   magnification $M = s_v / d_l$ = {g.magnification:.0f}", side=1)
    ax.set_xlim(-40, 760)
    ax.set_ylim(-165, 165)
    ax.set_xlabel("z (mm), from the pupil", fontsize=8)
    ax.set_ylabel("x (mm)", fontsize=8)
    ax.tick_params(labelsize=7)

    fig.suptitle(f"Side view of the model, {g.name} preset (thin lens, paraxial; one axis)",
                 fontsize=11, x=0.055, ha="left")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    _shrink(path)


def _shrink(path: Path) -> None:
    """Re-save as a 256-colour palette PNG (line art: no visible loss, a third of the size)."""
    try:
        from PIL import Image
    except ImportError:  # Pillow comes with matplotlib; keep the RGBA file if it is missing
        return
    with Image.open(path) as image:
        small = image.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    small.save(path, optimize=True)


def main() -> None:
    geometry = DisplayGeometry.prototype()
    path = OUT / "geometry.png"
    geometry_figure(geometry, path)
    print(f"wrote {path} ({path.stat().st_size // 1024} KB)")


if __name__ == "__main__":
    main()
