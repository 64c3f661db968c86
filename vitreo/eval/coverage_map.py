"""The coverage map: the retina as the microscope sees it, each grid target coloured by outcome."""

from __future__ import annotations

import io

from PIL import Image, ImageDraw

PANEL = 360  # pixels per panel (chosen)
HALF_SPAN_MM = 9.5  # the panel spans ±9.5 mm around the optical axis: the pupil (5.85 mm) and the trocar
COLOURS = {"reached": (40, 200, 90), "missed": (230, 60, 50), "visible": (90, 90, 110)}


def _panel(eye, records, title: str) -> Image.Image:
    img = Image.new("RGB", (PANEL, PANEL + 40), (18, 18, 24))
    d = ImageDraw.Draw(img)
    s = PANEL / (2 * HALF_SPAN_MM)
    c = PANEL / 2

    def px(x_mm: float, y_mm: float) -> tuple[float, float]:
        return c + x_mm * s, c - y_mm * s  # microscope view from above: +x right, +y up

    r = eye.cornea_radius_m * 1e3 * s
    d.ellipse([c - r, c - r, c + r, c + r], outline=COLOURS["visible"], width=2)  # the pupil: visible region
    for rec in records:
        x, y, _ = rec.target_eye_mm
        u, v = px(x, y)
        col = COLOURS["reached"] if rec.reached else COLOURS["missed"]
        d.ellipse([u - 3, v - 3, u + 3, v + 3], fill=col)
    tro = eye.trocar_positions()[0] * 1e3
    u, v = px(tro[0], tro[1])
    d.rectangle([u - 4, v - 4, u + 4, v + 4], outline=(80, 140, 255), width=2)
    n = sum(r.reached for r in records)
    d.text((8, PANEL + 4), f"{title}: {n}/{len(records)} reached", fill=(230, 230, 230))
    d.text((8, PANEL + 20), "green reached, red missed, ring = pupil, square = trocar", fill=(160, 160, 170))
    return img


def coverage_map_png(eye, records, baseline_records=None, titles=("policy", "analytic baseline")) -> bytes:
    """PNG bytes: one panel for the policy and, if given, one for the baseline, side by side."""
    panels = [_panel(eye, records, titles[0])]
    if baseline_records is not None:
        panels.append(_panel(eye, baseline_records, titles[1]))
    out = Image.new("RGB", (PANEL * len(panels), PANEL + 40))
    for i, p in enumerate(panels):
        out.paste(p, (i * PANEL, 0))
    buf = io.BytesIO()
    out.save(buf, format="PNG")
    return buf.getvalue()
