"""The glove layout: which diode is which, which FSR channel belongs to which finger.

Each glove carries nine diodes and five fingertip force-sensing resistors (paper, Section II-A, Fig. 1).
Diodes are indexed by *role* in this fixed order everywhere in the library (``Recording.diodes[t, hand, role]``):

=====  ========  =====================================================================
index  role      where it sits
=====  ========  =====================================================================
0      THUMB     thumb nail
1      INDEX     index nail
2      MIDDLE    middle nail
3      RING      ring nail
4      LITTLE    little-finger nail
5      BACK1     mid-hand diode (``l_h1`` of eq. 13)
6      BACK2     mid-hand diode (``l_h2`` of eq. 13)
7      BACK3     third back-of-hand diode
8      WRIST     wrist diode: NOT rigid with the hand (assumption A2)
=====  ========  =====================================================================

FSR channels are indexed by finger in the order of :data:`FINGERS`. Hand 0 is the left hand, 1 the right.

The default names (``../CONTRACT``): markers ``<L|R>_<ROLE>``, FSR channels ``<L|R>_FSR_<FINGER>``. A lab with
other names writes a ``LAYOUT.toml``::

    [markers.left]          # role = the lab's marker name (or a list of accepted names)
    THUMB = "LeftThumbNail"
    WRIST = "LWrist"
    [markers.right]
    THUMB = ["RightThumbNail", "RThumb"]
    [fsr.left]
    thumb = "Analog1"
    [axes]
    up = "y"                # the file is Y-up; the library is Z-up (default "z")
    [index_order]           # for files without labels: marker index -> "L_THUMB" style role names
    markers = ["L_THUMB", "L_INDEX", ...]
    [object]                # optional: markers fixed on the object itself, in a chosen order
    markers = ["Obj1", "Obj2", ["Obj3", "Bottle3"]]   # each a name or a list of accepted names

Roles not listed keep their default names. A role may be mapped to ``""`` to say the glove has no such diode.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path

from .errors import LayoutError

__all__ = [
    "HANDS",
    "HAND_PREFIX",
    "DIODE_ROLES",
    "FINGERS",
    "NAIL",
    "BACK1",
    "BACK2",
    "BACK3",
    "WRIST",
    "RIGID_ROLES",
    "GloveLayout",
    "default_layout",
    "load_layout",
]

HANDS: tuple[str, str] = ("left", "right")
HAND_PREFIX: tuple[str, str] = ("L", "R")
DIODE_ROLES: tuple[str, ...] = ("THUMB", "INDEX", "MIDDLE", "RING", "LITTLE", "BACK1", "BACK2", "BACK3", "WRIST")
FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")
#: diode index of each finger's nail diode, in FINGERS order
NAIL: tuple[int, ...] = (0, 1, 2, 3, 4)
BACK1, BACK2, BACK3, WRIST = 5, 6, 7, 8
#: the diodes that are rigid with the hand while it grasps (all but the wrist, assumption A2)
RIGID_ROLES: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7)

_AXES = ("x", "y", "z")


@dataclasses.dataclass(frozen=True)
class GloveLayout:
    """Names of the markers and FSR channels of both gloves, by role.

    Attributes
    ----------
    markers : tuple of 2 tuples of 9 tuples of str
        ``markers[hand][role]``: the names accepted for that diode in a file (first is canonical); an empty
        tuple means the glove has no such diode.
    fsr : tuple of 2 tuples of 5 tuples of str
        ``fsr[hand][finger]``: accepted FSR channel names.
    up_axis : {"x", "y", "z"}
        The vertical axis of files read with this layout; readers rotate it onto +z.
    index_order : tuple of str or None
        For files without marker labels: ``"L_THUMB"``-style role names in the file's marker index order
        (``""`` for a marker to ignore).
    name : str
        Where the layout came from (``"default"`` or the TOML path).
    object_markers : tuple of tuples of str
        ``object_markers[j]``: the names accepted for the object's ``j``-th marker (first is canonical); empty
        (the default) when the object carries no markers. ``Recording.object_markers[:, j]`` is that marker.
    """

    markers: tuple[tuple[tuple[str, ...], ...], ...]
    fsr: tuple[tuple[tuple[str, ...], ...], ...]
    up_axis: str = "z"
    index_order: tuple[str, ...] | None = None
    name: str = "default"
    object_markers: tuple[tuple[str, ...], ...] = ()

    def __post_init__(self) -> None:
        if len(self.markers) != 2 or any(len(m) != len(DIODE_ROLES) for m in self.markers):
            raise LayoutError(
                f"layout {self.name!r}: markers must name 2 hands x {len(DIODE_ROLES)} roles {DIODE_ROLES}"
            )
        if len(self.fsr) != 2 or any(len(f) != len(FINGERS) for f in self.fsr):
            raise LayoutError(f"layout {self.name!r}: fsr must name 2 hands x {len(FINGERS)} fingers {FINGERS}")
        if self.up_axis not in _AXES:
            raise LayoutError(f"layout {self.name!r}: [axes] up must be one of x, y, z, not {self.up_axis!r}")
        seen: dict[str, str] = {}
        for h in range(2):
            for r, names in enumerate(self.markers[h]):
                for n in names:
                    where = f"{HAND_PREFIX[h]}_{DIODE_ROLES[r]}"
                    if n in seen and seen[n] != where:
                        raise LayoutError(
                            f"layout {self.name!r}: marker name {n!r} is given to both {seen[n]} and {where}; "
                            "each name may stand for one diode only"
                        )
                    seen[n] = where
        for j, names in enumerate(self.object_markers):
            if not names:
                raise LayoutError(f"layout {self.name!r}: [object] markers[{j}] has no name; give each object marker one")
            for n in names:
                if n in seen and seen[n] != f"object marker {j}":
                    raise LayoutError(
                        f"layout {self.name!r}: marker name {n!r} is given to both {seen[n]} and object marker {j}; "
                        "each name may stand for one marker only"
                    )
                seen[n] = f"object marker {j}"
        if self.index_order is not None:
            valid = {role_name(h, r) for h in range(2) for r in range(len(DIODE_ROLES))}
            for i, n in enumerate(self.index_order):
                if n and n not in valid:
                    raise LayoutError(
                        f"layout {self.name!r}: [index_order] markers[{i}] = {n!r} is not a role name; "
                        f"use names like 'L_THUMB' or 'R_WRIST' (or '' to skip a marker)"
                    )

    # -- look-ups -------------------------------------------------------------------------------------
    def marker_names(self, hand: int, role: int) -> tuple[str, ...]:
        return self.markers[hand][role]

    def fsr_names(self, hand: int, finger: int) -> tuple[str, ...]:
        return self.fsr[hand][finger]

    def find_markers(self, labels: Sequence[str]) -> dict[tuple[int, int], int]:
        """Map ``(hand, role)`` to the index of its marker in ``labels`` (labels matched case-sensitively,
        then case-insensitively, after stripping white space and a ``subject:`` prefix)."""
        return _match(labels, self.markers, len(DIODE_ROLES))

    def find_fsr(self, labels: Sequence[str]) -> dict[tuple[int, int], int]:
        """Map ``(hand, finger)`` to the index of its FSR channel in ``labels``."""
        return _match(labels, self.fsr, len(FINGERS))

    def object_marker_names(self) -> tuple[str, ...]:
        """The canonical name of each object marker, in ``Recording.object_markers`` order."""
        return tuple(names[0] for names in self.object_markers)

    def find_object_markers(self, labels: Sequence[str]) -> dict[int, int]:
        """Map each object marker's index ``j`` to the index of its marker in ``labels`` (matched as markers)."""
        return _match_names(labels, self.object_markers)

    # -- serialisation --------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "up_axis": self.up_axis,
            "markers": [[list(n) for n in hand] for hand in self.markers],
            "fsr": [[list(n) for n in hand] for hand in self.fsr],
            "index_order": None if self.index_order is None else list(self.index_order),
            "object_markers": [list(n) for n in self.object_markers],
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> "GloveLayout":
        try:
            return cls(
                markers=tuple(tuple(tuple(n) for n in hand) for hand in d["markers"]),
                fsr=tuple(tuple(tuple(n) for n in hand) for hand in d["fsr"]),
                up_axis=d.get("up_axis", "z"),
                index_order=None if d.get("index_order") is None else tuple(d["index_order"]),
                name=d.get("name", "stored"),
                object_markers=tuple(tuple(n) for n in d.get("object_markers", ())),
            )
        except (KeyError, TypeError) as exc:
            raise LayoutError(f"stored layout is malformed ({exc}); expected keys markers, fsr") from None

    def to_json(self) -> str:
        return json.dumps(self.to_dict())


def role_name(hand: int, role: int) -> str:
    """``role_name(0, 0) == "L_THUMB"``."""
    return f"{HAND_PREFIX[hand]}_{DIODE_ROLES[role]}"


def fsr_name(hand: int, finger: int) -> str:
    """``fsr_name(1, 1) == "R_FSR_INDEX"``."""
    return f"{HAND_PREFIX[hand]}_FSR_{FINGERS[finger].upper()}"


def default_layout() -> GloveLayout:
    """The default 9-diode / 5-FSR layout: markers ``L_THUMB`` ... ``R_WRIST``, channels ``L_FSR_THUMB`` ..."""
    return GloveLayout(
        markers=tuple(tuple((role_name(h, r),) for r in range(len(DIODE_ROLES))) for h in range(2)),
        fsr=tuple(tuple((fsr_name(h, f),) for f in range(len(FINGERS))) for h in range(2)),
    )


def _norm(label: str) -> str:
    s = label.strip()
    if ":" in s:  # Vicon / Nexus "Subject:Marker"
        s = s.split(":", 1)[1]
    return s


def _match_names(labels: Sequence[str], accepted: Sequence[Sequence[str]]) -> dict[int, int]:
    """Map ``k`` to the index in ``labels`` of the first of ``accepted[k]`` found (exact, then case-insensitive)."""
    exact: dict[str, int] = {}
    lower: dict[str, int] = {}
    for i, lab in enumerate(labels):
        n = _norm(str(lab))
        exact.setdefault(n, i)
        lower.setdefault(n.lower(), i)
    found: dict[int, int] = {}
    for k, names in enumerate(accepted):
        for name in names:
            if name in exact:
                found[k] = exact[name]
                break
            if name.lower() in lower:
                found[k] = lower[name.lower()]
                break
    return found


def _match(labels: Sequence[str], table, n_roles: int) -> dict[tuple[int, int], int]:
    return {(h, r): i for h in range(2) for r, i in _match_names(labels, table[h][:n_roles]).items()}


def load_layout(path: str | Path) -> GloveLayout:
    """Read a ``LAYOUT.toml`` (format in the module docstring); unknown roles or sections are errors."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise LayoutError(f"{path}: layout file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise LayoutError(f"{path}: not valid TOML ({exc}); see the LAYOUT.toml format in the README") from None
    base = default_layout()
    markers = [list(hand) for hand in base.markers]
    fsr = [list(hand) for hand in base.fsr]
    known = {"markers", "fsr", "axes", "index_order", "name", "object"}
    for key in doc:
        if key not in known:
            raise LayoutError(f"{path}: unknown section [{key}]; expected one of {sorted(known)}")

    def names(value, where: str) -> tuple[str, ...]:
        if isinstance(value, str):
            return (value,) if value else ()
        if isinstance(value, list) and all(isinstance(v, str) for v in value):
            return tuple(v for v in value if v)
        raise LayoutError(f"{path}: {where} must be a name or a list of names, not {value!r}")

    for section, table, roles, upper in (("markers", markers, DIODE_ROLES, True), ("fsr", fsr, FINGERS, False)):
        sec = doc.get(section, {})
        if not isinstance(sec, dict):
            raise LayoutError(f"{path}: [{section}] must be a table with 'left' and 'right' sub-tables")
        for hand_name, entries in sec.items():
            if hand_name not in HANDS:
                raise LayoutError(f"{path}: [{section}.{hand_name}] is not a hand; use [{section}.left] or [{section}.right]")
            h = HANDS.index(hand_name)
            for role, value in entries.items():
                key = role.upper() if upper else role.lower()
                if key not in roles:
                    raise LayoutError(
                        f"{path}: [{section}.{hand_name}] {role!r} is not a role; expected one of {', '.join(roles)}"
                    )
                table[h][roles.index(key)] = names(value, f"[{section}.{hand_name}] {role}")
    up = doc.get("axes", {}).get("up", "z")
    order = doc.get("index_order", {}).get("markers")
    obj = doc.get("object", {})
    if not isinstance(obj, dict) or set(obj) - {"markers"}:
        raise LayoutError(f"{path}: [object] takes one key, markers = [names...]; got {obj!r}")
    obj_markers = obj.get("markers", [])
    if not isinstance(obj_markers, list):
        raise LayoutError(f"{path}: [object] markers must be a list of names, not {obj_markers!r}")
    return GloveLayout(
        markers=tuple(tuple(h) for h in markers),
        fsr=tuple(tuple(h) for h in fsr),
        up_axis=str(up).lower(),
        index_order=None if order is None else tuple(order),
        name=str(doc.get("name", path)),
        object_markers=tuple(names(v, f"[object] markers[{j}]") for j, v in enumerate(obj_markers)),
    )
