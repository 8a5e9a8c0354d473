"""Every GTSAM symbol family in one table, and key_label() for messages.

=====  ==========================================  ===========
char   variable                                     index
=====  ==========================================  ===========
c      static camera pose world_T_camera (Pose3)   position in scene.static_cameras
x      rig frame pose world_T_left (Pose3)          rig frame number
b      board corner, world (Point3, known)          4 * tag + corner
m      marker pose world_T_marker (Pose3)           tag id
n      marker corner, world (Point3)                4 * tag + corner
a      marker corner, marker frame (Point3, known)  4 * tag + corner
o      object pose world_T_object (Pose3)           position in scene.objects
k      object keypoint, world (Point3)              KP_STRIDE * object + keypoint
p      object keypoint, object frame (CAD, known)   KP_STRIDE * object + keypoint
q      continuous-symmetry object as labelled in    FRAME_STRIDE * object + frame
       one frame, world_T_object * Exp(phi d)
r      its keypoint in that frame, world (Point3)   KP_STRIDE * (FRAME_STRIDE * object + frame) + kp
=====  ==========================================  ===========
"""
from __future__ import annotations

import gtsam

KP_STRIDE = 100000
FRAME_STRIDE = 10_000_000

STATIC, RIG, BOARD_PT, MARKER, MARKER_PT, MARKER_LOCAL, OBJECT, KEYPOINT, KEYPOINT_CAD, PHASED, PHASED_KP = "cxbmnaokpqr"


def C(i: int) -> int:
    return gtsam.symbol(STATIC, i)


def X(frame: int) -> int:
    return gtsam.symbol(RIG, frame)


def B(tag: int, corner: int) -> int:
    return gtsam.symbol(BOARD_PT, 4 * tag + corner)


def M(tag: int) -> int:
    return gtsam.symbol(MARKER, tag)


def N(tag: int, corner: int) -> int:
    return gtsam.symbol(MARKER_PT, 4 * tag + corner)


def A(tag: int, corner: int) -> int:
    return gtsam.symbol(MARKER_LOCAL, 4 * tag + corner)


def O(obj: int) -> int:
    return gtsam.symbol(OBJECT, obj)


def K(obj: int, kp: int) -> int:
    return gtsam.symbol(KEYPOINT, KP_STRIDE * obj + kp)


def P(obj: int, kp: int) -> int:
    return gtsam.symbol(KEYPOINT_CAD, KP_STRIDE * obj + kp)


def Q(obj: int, frame: int) -> int:
    return gtsam.symbol(PHASED, FRAME_STRIDE * obj + frame)


def R(obj: int, frame: int, kp: int) -> int:
    return gtsam.symbol(PHASED_KP, KP_STRIDE * (FRAME_STRIDE * obj + frame) + kp)


def key_label(key: int, static_names=(), object_names=()) -> str:
    """A human name for a graph key, e.g. 'rig frame 120' or "object 'hammer' keypoint 3"."""
    s = gtsam.Symbol(key)
    ch, i = chr(s.chr()), s.index()

    def name(seq, j):
        return repr(seq[j]) if j < len(seq) else f"#{j}"

    if ch == STATIC:
        return f"static camera {name(static_names, i)}"
    if ch == RIG:
        return f"rig frame {i}"
    if ch == BOARD_PT:
        return f"board tag {i // 4} corner {i % 4}"
    if ch == MARKER:
        return f"marker {i}"
    if ch == MARKER_PT:
        return f"marker {i // 4} corner {i % 4}"
    if ch == MARKER_LOCAL:
        return f"marker {i // 4} corner {i % 4} (tag frame)"
    if ch == OBJECT:
        return f"object {name(object_names, i)}"
    if ch == KEYPOINT:
        return f"object {name(object_names, i // KP_STRIDE)} keypoint {i % KP_STRIDE}"
    if ch == PHASED:
        return f"object {name(object_names, i // FRAME_STRIDE)} as labelled in frame {i % FRAME_STRIDE}"
    if ch == PHASED_KP:
        of, kp = divmod(i, KP_STRIDE)
        return f"object {name(object_names, of // FRAME_STRIDE)} keypoint {kp} in frame {of % FRAME_STRIDE}"
    if ch == KEYPOINT_CAD:
        return f"object {name(object_names, i // KP_STRIDE)} keypoint {i % KP_STRIDE} (CAD)"
    return gtsam.DefaultKeyFormatter(key)


def key_in_message(text: str, candidates) -> int | None:
    """The graph key a GTSAM error message names, among ``candidates`` (the graph's keys).

    GTSAM's messages carry the raw key ("near variable 8214568720325384704 (Symbol: r30000016)"); its
    key formatter does not show a large index as it is (two r keys print alike as r30000016), so a
    printed symbol is used only when exactly one candidate prints that way."""
    import re
    cands = [int(k) for k in candidates]
    known = set(cands)
    for tok in re.findall(r"\b\d+\b", text):       # "near variable 8214568720325384704 (Symbol: r30000016)"
        if int(tok) in known:
            return int(tok)
    printed = {}
    for k in cands:
        printed.setdefault(gtsam.DefaultKeyFormatter(k), []).append(k)
    for tok in re.findall(r"\b[a-zA-Z]\d+\b", text):
        if len(printed.get(tok, ())) == 1:           # the formatter is lossy: two keys may print alike
            return printed[tok][0]
    return None
