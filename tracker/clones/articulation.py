"""Ground-truth (nonlinear) articulation of a procedural speaker and its viseme capture session.

Six articulatory controls drive the neutral head: the jaw rotates about the condyle axis and slides
forward, the lips protrude and round (rolling outwards), spread, and the upper and lower lips move
vertically; the skin around follows with smooth weights (skin sliding over the jaw). A capture
session records 35 postures (rest + 10 French vowels + 8 consonants in [a i u] contexts, as the
paper's ~34 visemes) with natural token variation, marker noise and head motion.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from render.camera import so3_exp
from tracker.clones.head import CAVITY, LOWER_TEETH, SKIN, UPPER_TEETH, HeadMesh, Morphology, _smooth

CONTROLS = ("jaw_angle", "jaw_slide", "protrusion", "spread", "upper_lip", "lower_lip")


@dataclass(frozen=True)
class Style:
    """Idiosyncrasies of a speaker's articulation (gains and placements)."""
    jaw_gain: float = 1.0
    protrusion_mm: float = 9.0
    rounding: float = 0.32        # relative narrowing of the mouth at full rounding
    spread_mm: float = 4.0        # outward motion of the mouth corners at full spreading
    upper_lip_mm: float = 4.0
    lower_lip_mm: float = 5.0
    condyle: tuple = (0.0, -8.0, 2.0)


class Articulator:
    """Nonlinear deformation of a head: X(c) for controls c = CONTROLS (6,)."""

    def __init__(self, head: HeadMesh, m: Morphology, style: Style):
        self.head, self.m, self.style = head, m, style
        X = head.X
        x, y, z = X[:, 0], X[:, 1], X[:, 2]
        z_front = X[head.part == SKIN, 2].max()
        front = _smooth(z, 10.0, 60.0)
        skin = head.part == SKIN
        # jaw: below a line rising from the lip line to the ear, fading toward the back
        jaw_line = m.lip_y + 1.0 + 38.0 * np.clip(np.abs(x) / m.half_width, 0, 1) ** 2
        wj = _smooth(y, jaw_line + 1.5, jaw_line - 9.0) * _smooth(z, -25.0, 15.0)
        wj = np.where(head.lip_side == -1, 1.0, np.where(head.lip_side == 1, 0.0, wj))
        wj[head.part == LOWER_TEETH] = 1.0
        wj[head.part == UPPER_TEETH] = 0.0
        cav = head.part == CAVITY
        wj[cav] = _smooth(y[cav], m.lip_y + 4, m.lip_y - 10)
        self.w_jaw = wj
        mw = m.mouth_half_width
        lat = np.exp(-((x / (1.15 * mw)) ** 4))                      # across the mouth
        lip_zone = lat * front * skin
        up_y = _smooth(y, m.subnasal_y + 2, m.lip_y + 0.5 * m.upper_lip_height)
        lo_y = _smooth(y, m.lip_y - m.lower_lip_height - 12, m.lip_y - 0.5 * m.lower_lip_height)
        self.w_up = lip_zone * np.where(y >= m.lip_y, up_y, 0.0)
        self.w_lo = lip_zone * np.where(y <= m.lip_y, lo_y, 0.0)
        self.w_up[head.lip_side == 1] = lat[head.lip_side == 1]
        self.w_lo[head.lip_side == -1] = lat[head.lip_side == -1]
        self.w_up[head.lip_side == -1] = 0.0
        self.w_lo[head.lip_side == 1] = 0.0
        # the vermilion (edge rows and border): rolls outwards with protrusion
        self.w_verm_up = self.w_up * _smooth(y, m.lip_y + m.upper_lip_height + 3, m.lip_y + 1)
        self.w_verm_lo = self.w_lo * _smooth(y, m.lip_y - m.lower_lip_height - 3, m.lip_y - 1)
        # corners region for rounding/spreading: all skin around the mouth
        self.w_peri = np.exp(-0.5 * ((y - m.lip_y) / 16.0) ** 2) * np.exp(-((x / (1.6 * mw)) ** 4)) * front * skin
        # cheeks lift with spreading (smiling) and the upper-lip levator; nose wings and tip follow
        self.w_cheek = np.exp(-0.5 * (((np.abs(x) - 48.0) / 12.0) ** 2 + ((y - m.eye_y + 16.0) / 12.0) ** 2)) * front * skin
        self.w_nose = np.exp(-0.5 * ((x / (0.6 * m.nose_width)) ** 2 + ((y - m.subnasal_y - 8.0) / 9.0) ** 2)) * front * skin
        self.z_front = z_front
        self.z_lip = X[head.lip_side == 1, 2].max()

    def deform(self, c: np.ndarray) -> np.ndarray:
        """Vertices (V, 3) for controls c (6,)."""
        c = np.asarray(c, dtype=np.float64)
        ang, slide, prot, spread, ul, ll = c
        st, m = self.style, self.m
        X = self.head.X.copy()
        x, y, z = X[:, 0], X[:, 1], X[:, 2]
        # lips (in the skull frame, before the jaw carries the lower half)
        lips = self.w_up + self.w_lo
        peri = self.w_peri
        mix = np.maximum(lips, 0.35 * peri)
        narrow = 1.0 - st.rounding * prot * mix + st.spread_mm / m.mouth_half_width * spread * mix
        nx = x * narrow
        xr = np.abs(x) / m.mouth_half_width
        dz = st.protrusion_mm * prot * (lips + 0.35 * peri) * (1 - 0.5 * xr ** 2).clip(0) \
            - 3.0 * spread * peri * xr ** 2
        dy = st.upper_lip_mm * ul * self.w_up - st.lower_lip_mm * ll * self.w_lo \
            + 1.2 * spread * peri * xr ** 2 * np.sign(y - m.lip_y + 1e-9) * 0.3
        dy = dy + (1.6 * spread + 0.9 * ul) * self.w_cheek + (0.7 * ul - 0.4 * prot) * self.w_nose
        nx = nx + np.sign(x) * (0.9 * ul + 0.5 * spread) * self.w_nose * np.clip(np.abs(x) / 6.0, 0, 1)
        X = np.stack([nx, y + dy, z + dz], 1)
        # eversion: the vermilion rolls outwards about the lip line (nonlinear in prot)
        pivot_z = self.z_lip - 8.0 + st.protrusion_mm * prot
        for w, sgn in ((self.w_verm_up, -1.0), (self.w_verm_lo, 1.0)):
            roll = sgn * 0.25 * prot * w
            py, pz = X[:, 1] - m.lip_y, X[:, 2] - pivot_z
            cr, sr = np.cos(roll), np.sin(roll)
            X[:, 1] = np.where(w > 0, m.lip_y + cr * py - sr * pz, X[:, 1])
            X[:, 2] = np.where(w > 0, pivot_z + sr * py + cr * pz, X[:, 2])
        # jaw: rotation about the condyle axis (x), then forward slide, weighted (skin sliding)
        Rj = so3_exp(np.array([st.jaw_gain * ang, 0.0, 0.0]))
        cnd = np.asarray(st.condyle)
        Xj = (X - cnd) @ Rj.T + cnd + np.array([0.0, 0.0, slide])
        wj = self.w_jaw[:, None]
        return X + wj * (Xj - X)

    def lip_gap(self, c: np.ndarray) -> float:
        """Mean vertical gap (mm) between the upper and lower lip edges around the midline."""
        X = self.deform(c)
        up = np.flatnonzero(self.head.lip_side == 1)
        lo = np.flatnonzero(self.head.lip_side == -1)
        up = up[np.argsort(self.head.X[up, 0])]
        lo = lo[np.argsort(self.head.X[lo, 0])]
        mid = np.abs(self.head.X[up, 0]) < 0.15 * self.m.mouth_half_width
        return float(np.mean(X[up[mid], 1] - X[lo[mid], 1]))


# ------------------------------------------------------------------ visemes
#: Vowel targets: jaw angle (rad), jaw slide (mm), protrusion, spread, upper lip, lower lip.
VOWELS = {
    "a": (0.20, 0.5, 0.0, 0.3, 0.3, 0.4),
    "e": (0.10, 0.3, 0.0, 0.7, 0.2, 0.2),
    "E": (0.14, 0.3, 0.0, 0.5, 0.2, 0.3),
    "i": (0.06, 0.5, 0.0, 1.0, 0.3, 0.1),
    "y": (0.06, 0.8, 1.0, -0.4, 0.1, 0.1),
    "u": (0.07, 0.7, 1.0, -0.5, 0.0, 0.1),
    "o": (0.11, 0.5, 0.8, -0.3, 0.1, 0.2),
    "O": (0.16, 0.4, 0.5, -0.1, 0.2, 0.3),
    "2": (0.09, 0.6, 0.8, -0.3, 0.1, 0.1),
    "9": (0.14, 0.5, 0.6, -0.2, 0.2, 0.3),
}
CONTEXTS = ("a", "i", "u")
CONSONANTS = ("p", "f", "t", "s", "S", "k", "l", "R")
BILABIALS = ("p", "b", "m")


def consonant_target(cons: str, vowel: np.ndarray, art: Articulator) -> np.ndarray:
    """Controls of consonant `cons` coarticulated with vowel controls (6,)."""
    ang, slide, prot, spread, ul, ll = vowel
    if cons == "p":      # bilabial closure: lower lip raised until the lips touch
        c = np.array([0.45 * ang, slide, prot, 0.5 * spread, -0.2, 0.0])
        return close_lips(art, c)
    if cons == "f":      # labiodental: lower lip raised and tucked under the upper teeth
        return np.array([0.35 * ang + 0.02, slide - 1.5, 0.3 * prot, 0.3 * spread, 0.6, -0.9])
    if cons == "t":
        return np.array([0.3 * ang + 0.03, slide, prot, spread, ul, ll])
    if cons == "s":
        return np.array([0.15 * ang + 0.025, slide + 0.5, 0.7 * prot, spread + 0.2, 0.4, 0.0])
    if cons == "S":      # postalveolar: protruded, rounded, jaw nearly closed
        return np.array([0.2 * ang + 0.03, slide + 0.5, 1.0, -0.4, 0.3, 0.0])
    if cons == "k":
        return np.array([0.65 * ang + 0.02, slide, prot, spread, ul, ll])
    if cons == "l":
        return np.array([0.55 * ang + 0.03, slide, prot, spread, ul, ll])
    if cons == "R":
        return np.array([0.7 * ang + 0.03, slide, max(prot, 0.3), spread, ul, ll])
    raise ValueError(cons)


def close_lips(art: Articulator, c: np.ndarray) -> np.ndarray:
    """Adjust the lower-lip control so the lip gap at the midline is zero."""
    c = np.array(c, dtype=np.float64)
    a, b = -3.0, 3.0
    ga = art.lip_gap(np.r_[c[:5], a])
    for _ in range(40):                      # bisection on the lower-lip control
        mid = (a + b) / 2
        g = art.lip_gap(np.r_[c[:5], mid])
        if (g > 0) == (ga > 0):
            a, ga = mid, g
        else:
            b = mid
        if abs(g) < 1e-4:
            break
    c[5] = (a + b) / 2
    return c


def viseme_targets(art: Articulator) -> dict[str, np.ndarray]:
    """The capture corpus: label → controls (6,). 'sil' is the neutral (all zero)."""
    out = {"sil": np.zeros(6)}
    for v, c in VOWELS.items():
        out[v] = np.array(c, dtype=np.float64)
    for v in CONTEXTS:
        for k in CONSONANTS:
            out[f"{v}{k}{v}"] = consonant_target(k, out[v], art)
    return out


def capture_session(art: Articulator, seed: int, noise_mm: float = 0.15,
                    head_motion: bool = True) -> dict:
    """Simulate a motion-capture session of the viseme corpus.

    Returns dict with `points` (N, V, 3) mm in the capture frame (head motion included), `labels`
    (N,), `controls` (N, 6) true controls, `rigid` (N, 4, 4) true head motion.
    """
    rng = np.random.default_rng(seed)
    targets = viseme_targets(art)
    labels, pts, ctrl, rig = [], [], [], []
    for label, c in targets.items():
        c = c.copy()
        if label != "sil":                              # token variation
            c = c + rng.normal(0, [0.008, 0.15, 0.05, 0.05, 0.05, 0.05])
            if any(b in label[1:-1] for b in BILABIALS):
                c = close_lips(art, c)
        X = art.deform(c)
        T = np.eye(4)
        if head_motion and label != "sil":
            T[:3, :3] = so3_exp(rng.normal(0, 0.03, 3))
            T[:3, 3] = rng.normal(0, 4.0, 3)
        X = X @ T[:3, :3].T + T[:3, 3] + rng.normal(0, noise_mm, X.shape)
        labels.append(label)
        pts.append(X)
        ctrl.append(c)
        rig.append(T)
    return {"points": np.stack(pts), "labels": np.array(labels), "controls": np.stack(ctrl),
            "rigid": np.stack(rig)}
