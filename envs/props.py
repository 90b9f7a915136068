"""Task objects: a square peg held in the gripper, and a block with a chamfered hole."""

from __future__ import annotations

import numpy as np
from dm_control import composer, mjcf

PEG_HALF_WIDTH_M = 0.010  # 20 mm square peg
PEG_LENGTH_BELOW_GRASP_M = 0.050  # tip to grasp point; the peg's local +z points at its tip
PEG_LENGTH_ABOVE_GRASP_M = 0.010  # the part held between the fingers
PEG_MASS_KG = 0.05
HOLE_CLEARANCE_M = 0.0005  # per side: a 21 mm hole for a 20 mm peg, a snug fit
CHAMFER_M = 0.003  # 3 mm x 45 deg lead-in, as machined parts have
HOLE_DEPTH_M = 0.035
BLOCK_HALF_WIDTH_M = 0.05
BLOCK_HEIGHT_M = 0.05
PART_FRICTION = (0.3, 0.005, 0.0001)  # machined aluminium on steel, dry


class Peg(composer.Entity):
    """A square peg whose frame is the grasp point; its axis (+z) points at the tip."""

    def _build(self, name: str = "peg") -> None:
        self._mjcf_root = mjcf.RootElement(model=name)
        body = self._mjcf_root.worldbody.add("body", name="peg")
        body.gravcomp = 1.0
        half_length = (PEG_LENGTH_BELOW_GRASP_M + PEG_LENGTH_ABOVE_GRASP_M) / 2
        centre = (PEG_LENGTH_BELOW_GRASP_M - PEG_LENGTH_ABOVE_GRASP_M) / 2
        self._geom = body.add(
            "geom", name="peg", type="box", pos=(0, 0, centre),
            size=(PEG_HALF_WIDTH_M, PEG_HALF_WIDTH_M, half_length), mass=PEG_MASS_KG,
            rgba=(0.85, 0.55, 0.15, 1), friction=PART_FRICTION, contype=1, conaffinity=1,
            condim=3, group=2)
        self._tip_site = body.add("site", name="tip", pos=(0, 0, PEG_LENGTH_BELOW_GRASP_M),
                                  size=(0.003,), rgba=(1, 0, 0, 1))
        self._body = body

    @property
    def mjcf_model(self) -> mjcf.RootElement:
        return self._mjcf_root

    @property
    def geom(self) -> mjcf.Element:
        return self._geom

    @property
    def tip_site(self) -> mjcf.Element:
        return self._tip_site

    @property
    def body(self) -> mjcf.Element:
        return self._body


def _hole_walls() -> list[dict]:
    """The peg block: a square blind hole with a chamfered rim, in a 10 cm block."""
    h = PEG_HALF_WIDTH_M + HOLE_CLEARANCE_M
    return opening_walls((h, h), depth=HOLE_DEPTH_M, chamfer=CHAMFER_M,
                         outer=(BLOCK_HALF_WIDTH_M, BLOCK_HALF_WIDTH_M),
                         floor_bottom=-BLOCK_HEIGHT_M)


def opening_walls(half: tuple[float, float], *, depth: float, chamfer: float,
                  outer: tuple[float, float], floor_bottom: float | None = None) -> list[dict]:
    """Box geoms of a plate with a rectangular opening and a 45 deg chamfer on its rim.

    Each side is a lower wall (flush with the opening), an upper wall set back by the
    chamfer, and a box rotated 45 deg whose face is the chamfer. With ``floor_bottom`` the
    opening is blind (a floor from ``-depth`` down to it); without, it goes through.
    Coordinates: plate frame, origin at the opening's centre on the top surface, z up;
    ``half`` and ``outer`` are the opening's and the plate's half sizes along x and y.
    """
    c = chamfer
    top = 0.0
    geoms = []
    if floor_bottom is not None:
        geoms.append(dict(name="floor", size=(outer[0], outer[1], (-floor_bottom - depth) / 2),
                          pos=(0, 0, (floor_bottom - depth) / 2)))
    side = np.sqrt(2) * c / 2  # half side of the chamfer box: its face spans the chamfer
    for k, (axis, sign) in enumerate([(0, 1), (0, -1), (1, 1), (1, -1)]):
        h, other = half[axis], half[1 - axis]

        def place(inner: float, z_low: float, z_high: float, name: str) -> dict:
            half_thickness = (outer[axis] - inner) / 2
            centre = sign * (inner + half_thickness)
            # x-walls span the whole plate; y-walls fit between them
            span = outer[1] if axis == 0 else half[0]
            size = [0.0, 0.0, (z_high - z_low) / 2]
            size[axis], size[1 - axis] = half_thickness, span
            pos = [0.0, 0.0, (z_high + z_low) / 2]
            pos[axis] = centre
            return dict(name=f"{name}_{k}", size=tuple(size), pos=tuple(pos))

        geoms.append(place(h, -depth, top - c, "wall"))
        upper = place(h + c, top - c, top, "rim")
        if axis == 1:  # the y rims must meet the x rims, which sit further out
            size = list(upper["size"])
            size[0] = half[0] + c
            upper["size"] = tuple(size)
        geoms.append(upper)
        # Chamfer face: the line from (h, -c) to (h + c, 0) in the (outward, z) plane.
        midpoint = np.array([h + c / 2, -c / 2])
        outward_down = np.array([1.0, -1.0]) / np.sqrt(2)
        centre_2d = midpoint + side * outward_down
        pos = [0.0, 0.0, centre_2d[1]]
        pos[axis] = sign * centre_2d[0]
        size = [side, side, side]
        size[1 - axis] = other + c
        rot_axis = [0.0, 0.0, 0.0]
        rot_axis[1 - axis] = 1.0
        angle = np.pi / 4 * (sign if axis == 0 else -sign)
        quat = (np.cos(angle / 2), *(np.sin(angle / 2) * np.array(rot_axis)))
        geoms.append(dict(name=f"chamfer_{k}", size=tuple(size), pos=tuple(pos),
                          quat=tuple(quat)))
    return geoms


class HoleBlock(composer.Entity):
    """A fixed block with a chamfered square hole. ``entrance`` is a site at the hole's
    centre on the top surface whose +z points *into* the hole (the insertion direction) and
    whose x/y axes are parallel to the hole's sides."""

    def _build(self, name: str = "hole_block") -> None:
        self._mjcf_root = mjcf.RootElement(model=name)
        body = self._mjcf_root.worldbody.add("body", name="block", pos=(0, 0, BLOCK_HEIGHT_M))
        self._geoms = [
            body.add("geom", type="box", rgba=(0.45, 0.5, 0.6, 1), friction=PART_FRICTION,
                     contype=1, conaffinity=1, condim=3, group=2, **spec)
            for spec in _hole_walls()
        ]
        # Rotated pi about x: +z points down into the hole, x stays along the block's x.
        self._entrance = body.add("site", name="entrance", pos=(0, 0, 0), quat=(0, 1, 0, 0),
                                  size=(0.004,), rgba=(0, 0, 1, 1))
        self._body = body

    @property
    def mjcf_model(self) -> mjcf.RootElement:
        return self._mjcf_root

    @property
    def geoms(self) -> list[mjcf.Element]:
        return self._geoms

    @property
    def entrance(self) -> mjcf.Element:
        return self._entrance
