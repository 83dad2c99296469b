"""Wound tissue colour classes of recorded colours: red granulation, yellow slough, black
necrosis (the red-yellow-black scheme of wound assessment, docs/measure.md).

The thresholds are the colour detector's (``nbv.detection.ColorDetectorConfig``, CIELAB), so
the points ``measure`` calls wound are the pixels ``nbv`` detected the wound by.
"""

from __future__ import annotations

import numpy as np

from surfcli.nbv.detection import ColorDetectorConfig

NONE, RED, YELLOW, BLACK = 0, 1, 2, 3
CLASS_NAMES = {RED: "red", YELLOW: "yellow", BLACK: "black"}


def tissue_classes(colors: np.ndarray, config: ColorDetectorConfig | None = None) -> np.ndarray:
    """Class of each colour: 0 not wound, 1 red, 2 yellow, 3 black.

    Parameters
    ----------
    colors : (n, 3) uint8 sRGB

    Returns
    -------
    (n,) int8. A colour that is both dark and red counts as black (eschar is judged by
    darkness first), yellow before red.
    """
    from surfcli.nbv.detection import srgb_to_lab

    c = config or ColorDetectorConfig()
    colors = np.asarray(colors)
    if colors.ndim != 2 or colors.shape[1] != 3:
        raise ValueError(f"colors must be (n, 3), got {colors.shape}")
    lab = srgb_to_lab(colors)
    L, a, b = lab[:, 0], lab[:, 1], lab[:, 2]
    hue = np.degrees(np.arctan2(b, a))
    red = (np.hypot(a, b) >= c.granulation_min_chroma) & (hue > -30) & (hue < 60)
    yellow = (b >= c.slough_min_b) & (a < c.slough_max_a) & (L > 40)
    dark = (L < c.necrotic_max_L) & (colors.astype(np.int32).sum(axis=1) > 0)
    out = np.zeros(len(colors), np.int8)
    out[red] = RED
    out[yellow] = YELLOW
    out[dark] = BLACK
    return out


def thresholds_text(config: ColorDetectorConfig | None = None) -> str:
    """The thresholds as one sentence (measure.json's ``tissue.thresholds``)."""
    c = config or ColorDetectorConfig()
    return (f"CIELAB (D65): black L* < {c.necrotic_max_L:g}; yellow b* >= {c.slough_min_b:g}, "
            f"a* < {c.slough_max_a:g}, L* > 40; red chroma >= {c.granulation_min_chroma:g}, "
            "hue -30..60 deg; shares of the seen bed area (each plan-view pixel weighted by "
            "its surface area)")
