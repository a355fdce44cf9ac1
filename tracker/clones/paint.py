"""Procedural textures of a speaker: the skin atlas painted from neutral 3D positions.

Every texel of the (warped cylindrical) skin map knows its neutral 3D position; colours are painted
as functions of it: skin with micro-texture, hair, eyebrows, eyes, nostrils, lips with the vermilion
border. Three key textures differ by the creases of their posture: [a] nasolabial folds and an
open-mouth chin, [afa] the lower lip tucked (deep mentolabial crease), [upu] radial perioral
wrinkles of protrusion. The strip under the skin map holds the teeth and the mouth cavity.
"""
from __future__ import annotations

import cv2
import numpy as np

from tracker.clones.head import SKIN_V, HeadMesh, Morphology, texel_positions

KEYS = ("a", "afa", "upu")


def _noise(rng: np.random.Generator, size: int, scales=(4, 16, 64, 256), amps=(1.0, 0.6, 0.5, 0.4)):
    """Multi-octave value noise (size, size), zero mean, unit-ish amplitude."""
    out = np.zeros((size, size), np.float32)
    for s, a in zip(scales, amps):
        n = max(2, size // s)
        g = rng.standard_normal((n, n)).astype(np.float32)
        out += a * cv2.resize(g, (size, size), interpolation=cv2.INTER_CUBIC)
    return out / np.sqrt(sum(a * a for a in amps))


def _mix(img, mask, colour):
    m = np.clip(mask, 0, 1)[..., None]
    img *= 1 - m
    img += m * np.asarray(colour, np.float32)


def _soft(d, width):
    """1 inside (d < 0), 0 outside, linear over `width`."""
    return np.clip(0.5 - d / width, 0, 1)


def paint_textures(head: HeadMesh, m: Morphology, seed: int, size: int = 1024) -> np.ndarray:
    """The K = 3 key textures (3, size, size, 3) uint8 RGB, in KEYS order."""
    rng = np.random.default_rng(seed)
    P, theta = texel_positions(head, m, size)
    x, y, z = P[..., 0], P[..., 1], P[..., 2]
    ax = np.abs(x)
    front = np.cos(theta) > 0
    img = np.empty((size, size, 3), np.float32)
    img[:] = (206, 158, 136)
    low = _noise(rng, size, (8, 32), (1.0, 0.5))
    pores = _noise(rng, size, (1, 2), (1.0, 0.7))
    img += (9 * low + 11 * pores)[..., None] * np.array([1.0, 0.85, 0.8], np.float32)
    # cheeks blush, freckle-like spots
    _mix(img, 0.25 * np.exp(-(((ax - 45) / 14) ** 2 + ((y - m.lip_y - 20) / 14) ** 2)) * front, (200, 120, 110))
    spots = (_noise(rng, size, (2,), (1.0,)) > 2.2) & front
    _mix(img, 0.35 * spots, (150, 100, 80))
    # hair: above the hairline and on the back of the head
    back = np.clip((0.35 - np.cos(theta)) / 1.1, 0, 1)
    hairline = 74 + 0.006 * x ** 2 * (1 - back) - 88 * back ** 1.5
    ear = np.exp(-(((np.abs(theta) - np.pi / 2 - 0.12) / 0.2) ** 2 + ((y - 4) / 20) ** 2))
    hair = _soft(hairline - y, 3.0) * (1 - np.clip(2.5 * ear, 0, 1))
    strands = _noise(rng, size, (1, 3), (1.0, 0.5))
    _mix(img, np.clip(hair, 0, 1), (62, 44, 34))
    img += (hair * 14 * strands)[..., None]
    # ears: pinker, with the shadow of the ear canal
    _mix(img, 0.5 * np.clip(2 * ear, 0, 1), (196, 134, 120))
    _mix(img, 0.7 * np.exp(-(((np.abs(theta) - np.pi / 2 - 0.12) / 0.05) ** 2 + ((y - 2) / 4) ** 2)), (90, 50, 45))
    # eyebrows: arched strokes
    brow_y = m.eye_y + 15 - 0.006 * (ax - m.eye_x) ** 2
    brow = _soft(np.abs(y - brow_y) - 2.2, 1.2) * _soft(np.abs(ax - m.eye_x - 2) - 20, 2.0) * front
    _mix(img, brow * (0.75 + 0.25 * np.clip(strands, -1, 1)), (72, 50, 40))
    # eyes: sclera, iris, pupil, lid lines
    ex = ax - m.eye_x
    ey = y - m.eye_y
    eye_d = np.sqrt((ex / 13.0) ** 2 + (ey / (m.iris_radius + 0.3)) ** 2) - 1
    _mix(img, _soft(eye_d, 0.08) * front, (236, 230, 224))
    r = np.sqrt(ex ** 2 + ey ** 2)
    iris = _soft(r - m.iris_radius, 0.6) * front
    ang = np.arctan2(ey, ex)
    _mix(img, iris, (88, 64, 44))
    img += (iris * 18 * np.sin(18 * ang))[..., None]
    _mix(img, _soft(r - 2.2, 0.4) * front, (14, 10, 10))
    _mix(img, 0.8 * _soft(np.abs(eye_d) - 0.06, 0.05) * front, (70, 45, 40))
    # nostrils
    nd = np.sqrt(((ax - 5.2) / 3.6) ** 2 + ((y - m.subnasal_y - 2.6) / 2.0) ** 2) - 1
    _mix(img, _soft(nd, 0.25) * front * (z > 80), (52, 26, 24))
    # lips: vermilion with a Cupid's bow, the border roll, lip lines, the contact line
    xc = m.mouth_half_width
    t = np.clip(1 - (x / xc) ** 2, 0, 1)
    h_up = m.upper_lip_height * t ** 0.45 * (1 - 0.18 * np.exp(-(x / 2.5) ** 2)) \
        + 1.0 * np.exp(-((ax - 6) / 3) ** 2)
    h_lo = m.lower_lip_height * t ** 0.5
    lip = front & (z > 60)
    verm = np.where(y >= m.lip_y, _soft((y - m.lip_y) - h_up, 0.5), _soft((m.lip_y - y) - h_lo, 0.5)) * lip
    verm *= _soft(ax - xc, 0.8)
    _mix(img, 0.45 * _soft(np.abs(y - m.lip_y - h_up - 0.6) - 0.45, 0.3) * lip * (ax < xc), (232, 186, 166))
    _mix(img, verm, (176, 82, 88))
    img += (verm * 10 * np.sin(x * 2.1 + 3 * low))[..., None]
    _mix(img, 0.7 * _soft(np.abs(y - m.lip_y) - 0.5, 0.3) * lip * (ax < xc), (96, 38, 44))
    base = img.copy()

    def crease(dist, width, strength):
        return strength * _soft(dist - width / 2, width) * front

    out = []
    for key in KEYS:
        img = base.copy()
        if key == "a":        # nasolabial folds, chin shadow of the open mouth
            for s in (1, -1):
                p0 = np.array([s * (m.nose_width / 2 + 3), m.subnasal_y + 5])
                p1 = np.array([s * (xc + 7), m.lip_y - 6])
                d = _segment_distance(x, y, p0, p1)
                _mix(img, crease(d, 1.6, 0.55), (150, 98, 84))
            _mix(img, 0.25 * np.exp(-((x / 14) ** 2 + ((y - m.chin_y - 30) / 8) ** 2)) * front, (170, 120, 100))
        elif key == "afa":    # lower lip tucked: deep mentolabial crease, bright upper-lip roll
            yc = m.lip_y - m.lower_lip_height - 3 - 0.01 * x ** 2
            _mix(img, crease(np.abs(y - yc), 1.8, 0.7) * (ax < xc + 4), (140, 88, 76))
            _mix(img, 0.3 * np.exp(-((x / 9) ** 2 + ((y - m.lip_y - 14) / 5) ** 2)) * front, (226, 178, 156))
        else:                 # upu: radial perioral wrinkles
            ang = np.arctan2(y - m.lip_y, x / 1.6)
            rr = np.sqrt((x / 1.6) ** 2 + (y - m.lip_y) ** 2)
            ray = np.abs(np.sin(ang * 14))
            ring = (rr > 10) & (rr < 19) & (np.where(y > m.lip_y, y - m.lip_y - h_up, m.lip_y - y - h_lo) > 0.5)
            _mix(img, 0.55 * _soft(ray - 0.12, 0.1) * ring * front, (150, 100, 86))
        _paint_mouth_strip(img, rng, size)
        out.append(np.clip(img + 0.5, 0, 255).astype(np.uint8))
    return np.stack(out)


def _segment_distance(x, y, p0, p1):
    d = p1 - p0
    t = np.clip(((x - p0[0]) * d[0] + (y - p0[1]) * d[1]) / (d @ d), 0, 1)
    return np.hypot(x - p0[0] - t * d[0], y - p0[1] - t * d[1])


def _paint_mouth_strip(img, rng, size):
    """Teeth (u < 0.5) and mouth cavity (u ≥ 0.5) in the strip v ≥ SKIN_V."""
    v0 = int(SKIN_V * size)
    strip = img[v0:]
    h, w = strip.shape[:2]
    strip[:] = (72, 24, 30)
    strip += (10 * _noise(rng, size, (2, 8), (1.0, 1.0))[:h])[..., None]
    u = (np.arange(w) + 0.5) / w
    teeth = u < 0.48
    gaps = np.abs(np.sin(np.pi * 14 * (u - 0.02) / 0.44)) < 0.12
    col = np.where(gaps[:, None], np.array([150, 140, 120]), np.array([238, 232, 214]))
    vv = (np.arange(h) + 0.5) / size + SKIN_V
    for lo, hi, gum_at_top in ((SKIN_V + 0.01, SKIN_V + 0.06, True), (SKIN_V + 0.065, SKIN_V + 0.115, False)):
        rows = (vv >= lo) & (vv < hi)
        strip[np.ix_(rows, teeth)] = col[teeth][None]
        gum = (vv >= (hi - 0.008 if gum_at_top else lo)) & (vv < (hi if gum_at_top else lo + 0.008))
        strip[np.ix_(gum, teeth)] = (190, 90, 95)
