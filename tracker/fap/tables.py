"""MPEG-4 face animation tables: the 68 FAPs, the 84 feature points, visemes and expressions.

Written from ../shared/reference/MPEG4_FAP.md and fap_table.csv (a test checks them against the
csv). FAP numbers are 1-based as in the standard; arrays indexed by FAP use index `fap - 1`.
"""
from __future__ import annotations

from dataclasses import dataclass

from .errors import FapError

N_FAPS = 68


@dataclass(frozen=True)
class Fap:
    """One FAP of the standard table.

    axis/sign: the model-frame axis (0 x, 1 y, 2 z; +x the face's left, +y up, +z forward) and
    sign of a positive value's displacement; axis is None for rotations (AU) and dilations.
    i_range/p_range: default coding ranges of value/QP (I and P frames), symmetric ±.
    """

    number: int
    name: str
    group: int
    fapu: str | None
    bidirectional: bool | None
    direction: str | None
    feature_point: str | None
    qp: int
    i_range: int | None
    p_range: int | None
    description: str
    aliases: tuple[str, ...] = ()

    @property
    def axis(self) -> int | None:
        if self.fapu == "AU":  # rotations (eyeballs, head, tongue roll) move no point linearly
            return None
        return _AXES.get(self.direction, (None, 0))[0]

    @property
    def sign(self) -> int:
        return _AXES.get(self.direction, (None, 0))[1]


_AXES = {"left": (0, 1), "right": (0, -1), "up": (1, 1), "down": (1, -1),
         "forward": (2, 1)}

# number, name, group, FAPU, U/B, direction, FP, QP, I range, P range, description
_ROWS = """\
1|viseme|1|||||1|||Viseme (viseme_select1, viseme_select2, viseme_blend, viseme_def)
2|expression|1|||||1|||Expression (expression_select1/2, intensity1/2, init_face, expression_def)
3|open_jaw|2|MNS|U|down|2.1|4|1080|360|Vertical jaw displacement (does not affect mouth opening)
4|lower_t_midlip|2|MNS|B|down|2.2|2|600|180|Vertical top middle inner lip displacement
5|raise_b_midlip|2|MNS|B|up|2.3|2|1860|600|Vertical bottom middle inner lip displacement
6|stretch_l_cornerlip|2|MW|B|left|2.4|2|600|180|Horizontal displacement of left inner lip corner
7|stretch_r_cornerlip|2|MW|B|right|2.5|2|600|180|Horizontal displacement of right inner lip corner
8|lower_t_lip_lm|2|MNS|B|down|2.6|2|600|180|Vertical displacement of midpoint between left corner and middle of top inner lip
9|lower_t_lip_rm|2|MNS|B|down|2.7|2|600|180|Vertical displacement of midpoint between right corner and middle of top inner lip
10|raise_b_lip_lm|2|MNS|B|up|2.8|2|1860|600|Vertical displacement of midpoint between left corner and middle of bottom inner lip
11|raise_b_lip_rm|2|MNS|B|up|2.9|2|1860|600|Vertical displacement of midpoint between right corner and middle of bottom inner lip
12|raise_l_cornerlip|2|MNS|B|up|2.4|2|600|180|Vertical displacement of left inner lip corner
13|raise_r_cornerlip|2|MNS|B|up|2.5|2|600|180|Vertical displacement of right inner lip corner
14|thrust_jaw|2|MNS|U|forward|2.1|1|600|180|Depth displacement of jaw
15|shift_jaw|2|MW|B|right|2.1|1|1080|360|Side to side displacement of jaw
16|push_b_lip|2|MNS|B|forward|2.3|1|1080|360|Depth displacement of bottom middle lip
17|push_t_lip|2|MNS|B|forward|2.2|1|1080|360|Depth displacement of top middle lip
18|depress_chin|2|MNS|B|up|2.10|1|420|180|Upward and compressing movement of the chin (like in sadness)
19|close_t_l_eyelid|3|IRISD|B|down|3.1|1|1080|600|Vertical displacement of top left eyelid
20|close_t_r_eyelid|3|IRISD|B|down|3.2|1|1080|600|Vertical displacement of top right eyelid
21|close_b_l_eyelid|3|IRISD|B|up|3.3|1|600|240|Vertical displacement of bottom left eyelid
22|close_b_r_eyelid|3|IRISD|B|up|3.4|1|600|240|Vertical displacement of bottom right eyelid
23|yaw_l_eyeball|3|AU|B|left|3.5|128|1200|420|Horizontal orientation of left eyeball
24|yaw_r_eyeball|3|AU|B|left|3.6|128|1200|420|Horizontal orientation of right eyeball
25|pitch_l_eyeball|3|AU|B|down|3.5|128|900|300|Vertical orientation of left eyeball
26|pitch_r_eyeball|3|AU|B|down|3.6|128|900|300|Vertical orientation of right eyeball
27|thrust_l_eyeball|3|ES|B|forward|3.5|1|600|180|Depth displacement of left eyeball
28|thrust_r_eyeball|3|ES|B|forward|3.6|1|600|180|Depth displacement of right eyeball
29|dilate_l_pupil|3|IRISD|B|growing|3.5|1|420|120|Dilation of left pupil
30|dilate_r_pupil|3|IRISD|B|growing|3.6|1|420|120|Dilation of right pupil
31|raise_l_i_eyebrow|4|ENS|B|up|4.1|2|900|360|Vertical displacement of left inner eyebrow
32|raise_r_i_eyebrow|4|ENS|B|up|4.2|2|900|360|Vertical displacement of right inner eyebrow
33|raise_l_m_eyebrow|4|ENS|B|up|4.3|2|900|360|Vertical displacement of left middle eyebrow
34|raise_r_m_eyebrow|4|ENS|B|up|4.4|2|900|360|Vertical displacement of right middle eyebrow
35|raise_l_o_eyebrow|4|ENS|B|up|4.5|2|900|360|Vertical displacement of left outer eyebrow
36|raise_r_o_eyebrow|4|ENS|B|up|4.6|2|900|360|Vertical displacement of right outer eyebrow
37|squeeze_l_eyebrow|4|ES|B|right|4.1|1|900|300|Horizontal displacement of left eyebrow
38|squeeze_r_eyebrow|4|ES|B|left|4.2|1|900|300|Horizontal displacement of right eyebrow
39|puff_l_cheek|5|ES|B|left|5.1|2|900|300|Horizontal displacement of left cheek
40|puff_r_cheek|5|ES|B|right|5.2|2|900|300|Horizontal displacement of right cheek
41|lift_l_cheek|5|ENS|U|up|5.3|2|600|180|Vertical displacement of left cheek
42|lift_r_cheek|5|ENS|U|up|5.4|2|600|180|Vertical displacement of right cheek
43|shift_tongue_tip|6|MW|B|right|6.1|1|1080|420|Horizontal displacement of tongue tip
44|raise_tongue_tip|6|MNS|B|up|6.1|1|1080|420|Vertical displacement of tongue tip
45|thrust_tongue_tip|6|MW|B|forward|6.1|1|1080|420|Depth displacement of tongue tip
46|raise_tongue|6|MNS|B|up|6.2|1|1080|420|Vertical displacement of tongue
47|tongue_roll|6|AU|U|concave upward|6.3, 6.4|512|1080|420|Rolling of the tongue into U shape
48|head_pitch|7|AU|B|down|7.1|170|1860|600|Head pitch angle from top of spine
49|head_yaw|7|AU|B|left|7.1|170|1860|600|Head yaw angle from top of spine
50|head_roll|7|AU|B|right|7.1|170|1860|600|Head roll angle from top of spine
51|lower_t_midlip_o|8|MNS|B|down|8.1|2|600|180|Vertical top middle outer lip displacement
52|raise_b_midlip_o|8|MNS|B|up|8.2|2|1860|600|Vertical bottom middle outer lip displacement
53|stretch_l_cornerlip_o|8|MW|B|left|8.3|2|600|180|Horizontal displacement of left outer lip corner
54|stretch_r_cornerlip_o|8|MW|B|right|8.4|2|600|180|Horizontal displacement of right outer lip corner
55|lower_t_lip_lm_o|8|MNS|B|down|8.5|2|600|180|Vertical displacement of midpoint between left corner and middle of top outer lip
56|lower_t_lip_rm_o|8|MNS|B|down|8.6|2|600|180|Vertical displacement of midpoint between right corner and middle of top outer lip
57|raise_b_lip_lm_o|8|MNS|B|up|8.7|2|1860|600|Vertical displacement of midpoint between left corner and middle of bottom outer lip
58|raise_b_lip_rm_o|8|MNS|B|up|8.8|2|1860|600|Vertical displacement of midpoint between right corner and middle of bottom outer lip
59|raise_l_cornerlip_o|8|MNS|B|up|8.3|2|600|180|Vertical displacement of left outer lip corner
60|raise_r_cornerlip_o|8|MNS|B|up|8.4|2|600|180|Vertical displacement of right outer lip corner
61|stretch_l_nose|9|ENS|B|left|9.1|1|540|120|Horizontal displacement of left side of nose
62|stretch_r_nose|9|ENS|B|right|9.2|1|540|120|Horizontal displacement of right side of nose
63|raise_nose|9|ENS|B|up|9.3|1|680|180|Vertical displacement of nose tip
64|bend_nose|9|ENS|B|right|9.3|1|900|180|Horizontal displacement of nose tip
65|raise_l_ear|10|ENS|B|up|10.1|1|900|240|Vertical displacement of left ear
66|raise_r_ear|10|ENS|B|up|10.2|1|900|240|Vertical displacement of right ear
67|pull_l_ear|10|ENS|B|left|10.3|1|900|300|Horizontal displacement of left ear
68|pull_r_ear|10|ENS|B|right|10.4|1|900|300|Horizontal displacement of right ear"""

#: Known alias names used by other implementations (Xface, Greta, visage, GPAC).
_ALIASES = {
    6: ("stretch_l_corner",), 7: ("stretch_r_corner",), 8: ("lower_t_lip_lm",),
    10: ("lower_b_lip_lm", "raise_b_lip_lm"), 11: ("lower_b_lip_rm", "raise_b_lip_rm"),
    12: ("raise_l_corner",), 13: ("raise_r_corner",),
    27: ("thrust_l_eyebal",), 28: ("thrust_r_eyebal",),
}
# (Some writers also drop the `_o` of FAPs 53/54/59/60; those names are FAPs 6/7/12/13's own, and
# a canonical name always wins.)


def _parse_rows() -> tuple[Fap, ...]:
    faps = []
    for line in _ROWS.splitlines():
        n, name, g, fapu, ub, d, fp, qp, ir, pr, desc = line.split("|")
        n = int(n)
        faps.append(Fap(n, name, int(g), fapu or None, {"B": True, "U": False}.get(ub),
                        d or None, fp or None, int(qp), int(ir) if ir else None,
                        int(pr) if pr else None, desc,
                        tuple(a for a in _ALIASES.get(n, ()) if a != name)))
    return tuple(faps)


#: The 68 FAPs; FAPS[k - 1].number == k.
FAPS: tuple[Fap, ...] = _parse_rows()

#: FAP numbers of each of the 10 groups (group 1 = FAP 1 and 2).
GROUPS: dict[int, tuple[int, ...]] = {
    g: tuple(f.number for f in FAPS if f.group == g) for g in range(1, 11)}

#: QP of each FAP, indexed by FAP number − 1.
QP = tuple(f.qp for f in FAPS)

#: Lip and jaw FAPs (groups 2 and 8, 26 FAPs).
LIP_FAPS = GROUPS[2] + GROUPS[8]

#: The paper's 8-FAP subset.
PAPER_8_FAPS = (3, 14, 16, 17, 51, 52, 53, 54)

#: Head rotation FAPs (pitch, yaw, roll).
HEAD_FAPS = (48, 49, 50)

_BY_NAME = {}
for _f in FAPS:
    for _n in (_f.name,) + _f.aliases:
        _BY_NAME.setdefault(_n.lower(), _f.number)


def fap(key: int | str) -> Fap:
    """The FAP with number `key` (1..68) or name/alias `key` (case-insensitive)."""
    if isinstance(key, str) and not key.strip().isdigit():
        number = _BY_NAME.get(key.strip().lower())
        if number is None:
            raise FapError(f"unknown FAP name {key!r}")
        return FAPS[number - 1]
    number = int(key)
    if not 1 <= number <= N_FAPS:
        raise FapError(f"FAP number must be 1..68, got {number}")
    return FAPS[number - 1]


# ----------------------------------------------------------------- feature points
#: The 84 feature points (groups 2..11) with their descriptions. Left/right follow the FAP table
#: (2.6/2.8 and 8.5/8.7 are the face's left ones), not CANDIDE-3's swapped wording.
FEATURE_POINTS: dict[str, str] = {
    "2.1": "Bottom of the chin", "2.2": "Middle point of inner upper lip contour",
    "2.3": "Middle point of inner lower lip contour", "2.4": "Left corner of inner lip contour",
    "2.5": "Right corner of inner lip contour",
    "2.6": "Midpoint between 2.2 and 2.4 on the inner upper lip contour (left)",
    "2.7": "Midpoint between 2.2 and 2.5 on the inner upper lip contour (right)",
    "2.8": "Midpoint between 2.3 and 2.4 on the inner lower lip contour (left)",
    "2.9": "Midpoint between 2.3 and 2.5 on the inner lower lip contour (right)",
    "2.10": "Chin boss", "2.11": "Chin left corner", "2.12": "Chin right corner",
    "2.13": "Left corner of jaw bone", "2.14": "Right corner of jaw bone",
    "3.1": "Center of upper inner left eyelid", "3.2": "Center of upper inner right eyelid",
    "3.3": "Center of lower inner left eyelid", "3.4": "Center of lower inner right eyelid",
    "3.5": "Center of the pupil of left eye", "3.6": "Center of the pupil of right eye",
    "3.7": "Outer corner of left eye", "3.8": "Inner corner of right eye",
    "3.9": "Center of lower outer left eyelid", "3.10": "Center of lower outer right eyelid",
    "3.11": "Inner corner of left eye", "3.12": "Outer corner of right eye",
    "3.13": "Center of upper outer left eyelid", "3.14": "Center of upper outer right eyelid",
    "4.1": "Inner corner of left eyebrow", "4.2": "Inner corner of right eyebrow",
    "4.3": "Uppermost point of the left eyebrow", "4.4": "Uppermost point of the right eyebrow",
    "4.5": "Outer corner of left eyebrow", "4.6": "Outer corner of right eyebrow",
    "5.1": "Center of the left cheek", "5.2": "Center of the right cheek",
    "5.3": "Left cheek bone", "5.4": "Right cheek bone",
    "6.1": "Tip of the tongue", "6.2": "Middle of the tongue body",
    "6.3": "Left border of the tongue", "6.4": "Right border of the tongue",
    "7.1": "Top of the spine (centre of head rotation)",
    "8.1": "Middle point of outer upper lip contour", "8.2": "Middle point of outer lower lip contour",
    "8.3": "Left corner of outer lip contour", "8.4": "Right corner of outer lip contour",
    "8.5": "Midpoint between 8.3 and 8.1 on the outer upper lip contour (left)",
    "8.6": "Midpoint between 8.4 and 8.1 on the outer upper lip contour (right)",
    "8.7": "Midpoint between 8.3 and 8.2 on the outer lower lip contour (left)",
    "8.8": "Midpoint between 8.4 and 8.2 on the outer lower lip contour (right)",
    "8.9": "Uppermost point of the right outer lip contour",
    "8.10": "Uppermost point of the left outer lip contour",
    "9.1": "Left nostril border", "9.2": "Right nostril border", "9.3": "Nose tip",
    "9.4": "Bottom right edge of nose", "9.5": "Bottom left edge of nose",
    "9.6": "Right upper edge of nose bone", "9.7": "Left upper edge of nose bone",
    "9.8": "Upper teeth, middle of the lower edge", "9.9": "Lower teeth, middle of the upper edge",
    "9.10": "Upper teeth, contact point with the lower teeth",
    "9.11": "Lower teeth, contact point with the upper teeth",
    "9.12": "Middle lower edge of nose bone (nose bump)", "9.13": "Left lower edge of nose bone",
    "9.14": "Right lower edge of nose bone", "9.15": "Bottom middle edge of nose",
    "10.1": "Top of left ear", "10.2": "Top of right ear", "10.3": "Back of left ear",
    "10.4": "Back of right ear", "10.5": "Bottom of left ear lobe",
    "10.6": "Bottom of right ear lobe", "10.7": "Lower contact point between left ear and face",
    "10.8": "Lower contact point between right ear and face",
    "10.9": "Upper contact point between left ear and face",
    "10.10": "Upper contact point between right ear and face",
    "11.1": "Middle border between hair and forehead", "11.2": "Right border between hair and forehead",
    "11.3": "Left border between hair and forehead", "11.4": "Top of skull",
    "11.5": "Hair thickness over 11.4", "11.6": "Back of skull",
}

#: The 15 visemes of FAP 1 (index = viseme_select value).
VISEMES = ("sil", "PP", "FF", "TH", "DD", "kk", "CH", "SS", "nn", "RR", "aa", "E", "ih", "oh", "ou")
VISEME_PHONEMES = ("", "p b m", "f v", "T D", "t d", "k g", "tS dZ S", "s z", "n l", "r", "A:",
                   "e", "I", "Q", "U")

#: The 7 expressions of FAP 2 (index = expression_select value).
EXPRESSIONS = ("neutral", "joy", "sadness", "anger", "fear", "disgust", "surprise")

#: Field names of the two high-level FAPs.
VISEME_FIELDS = ("viseme_select1", "viseme_select2", "viseme_blend", "viseme_def")
EXPRESSION_FIELDS = ("expression_select1", "expression_intensity1", "expression_select2",
                     "expression_intensity2", "init_face", "expression_def")
#: Maximum value of each field (minimum 0).
VISEME_MAX = (14, 14, 63, 1)
EXPRESSION_MAX = (6, 63, 6, 63, 1, 1)
