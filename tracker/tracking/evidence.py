"""Face evidence: is there a face where the track says it is? (issue 19 R6)

The photometric fit always returns *some* pose: on a video of noise it finds the pose where the
clone's texture best explains the noise, with a residual that can be lower than on a real face
(noise of low contrast). The residual alone cannot tell; the landmarks cannot either when they are
off (`--landmarks off`, synthetic calibrations) or found no face.

The evidence used here depends on the clone's own rendered texture only, not on the landmarks: the
normalised correlation between the observed grey levels of the face samples and the fitted model's
prediction (the clone's blended texture × the solved shading, `render.shading.evaluate`). With the
shading solved by least squares (a gain per shading monomial and a bias), the residual r = obs −
model is orthogonal to the model, so

    ncc = corr(obs, model) = sqrt(1 − rms(r)² / std(obs)²)

and both terms are already measured by every fit (`FitResult.residual`, `FitResult.contrast`).
Measured (2026-12-18, `default` clone unless said, per frame at the fit's finest level):

    synthetic recording (fapclone synth, 160×120)                    0.99
    GRID bbaf2n, its own clone, landmarks off (drifting)              0.18–0.52
    GRID bbaf2n, `default` clone, landmarks off                       0.29–0.33
    white noise (160×120, uniform 0..255)                             0.10–0.19

A tracked frame (ok, init, flagged) with less than MIN_FACE_EVIDENCE and no face found by the
landmarker in it is `lost`; so is one whose fitted feature points cannot be compared with the
landmarks found (they do not project into the image). `face_lost` is the one test, called from
`track_videos`.
"""
from __future__ import annotations

import math

__all__ = ["MIN_FACE_EVIDENCE", "face_evidence", "face_lost"]

#: Correlation under which a frame without landmarks holds no face (see the module docstring).
MIN_FACE_EVIDENCE = 0.25


def face_evidence(residual: float, contrast: float) -> float:
    """Normalised correlation of the observed face samples with the clone's fitted prediction, in
    [0, 1] (see the module docstring); 0 for an empty or flat fit (contrast 0, non-finite values).

    Args:
        residual: RMS grey-level residual of the fit (grey levels in [0, 1]).
        contrast: standard deviation of the observed grey levels at the same samples.
    """
    if not (math.isfinite(residual) and math.isfinite(contrast)) or contrast <= 0:
        return 0.0
    return math.sqrt(max(0.0, 1.0 - (residual / contrast) ** 2))


def face_lost(result, landmarks_found: bool, nme: float | None = None) -> bool:
    """Whether a frame the tracker calls tracked holds no face where the fit put it.

    Args:
        result: the frame's `FitResult` (None: no fit).
        landmarks_found: the landmarker found a face in the frame.
        nme: the fit's feature-point error against those landmarks (`tracking.real.region_nme`),
            None when not measured.
    Returns:
        With landmarks: True when the fit cannot be compared with them (a non-finite `nme`: the
        fitted feature points do not project into the image, e.g. at `fov_deg` 170). Without:
        True when the fit's `face_evidence` is under MIN_FACE_EVIDENCE.
    """
    if landmarks_found:
        return nme is not None and not math.isfinite(nme)
    if result is None:
        return True
    return face_evidence(float(result.residual), float(getattr(result, "contrast", 0.0))) < MIN_FACE_EVIDENCE
