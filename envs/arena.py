"""The workcell: a table top at z = 0 with the UR5 base at the origin, lights, cameras."""

from __future__ import annotations

from dm_control import composer, mjcf


# Rendering on a CPU (Mesa's llvmpipe): default visuals cost ~55 ms per 84x84 image
# (measured on this project's 2-core machine). Without shadows and multisampling, with the primitives tessellated coarsely and
# the table drawn as 4x4 grid cells instead of 40x40, one wrist image costs a few ms
# (``benchmarks/env_speed.py --obs pixels`` times it); in probes that changed one setting at
# a time, the tessellation and the table's grid were each worth about a third of it.
# ``reshil render`` raises the tessellation back for pictures meant for people.
FAST_QUALITY = dict(numslices=8, numstacks=4, numquads=1)
PICTURE_QUALITY = dict(numslices=28, numstacks=16, numquads=4)  # MuJoCo's defaults


class Workcell(composer.Arena):
    """Flat table, two lights and an overview camera, with rendering turned down for speed
    (no shadows, no multisampling, coarse tessellation; see ``FAST_QUALITY``)."""

    def _build(self, name: str = "workcell") -> None:
        super()._build(name=name)
        model = self._mjcf_root
        # implicitfast integrates the servo damping implicitly: stable at 4 ms steps.
        model.option.integrator = "implicitfast"
        model.visual.quality.shadowsize = 0
        model.visual.quality.offsamples = 0
        for name, value in FAST_QUALITY.items():
            setattr(model.visual.quality, name, value)
        model.visual.__getattr__("global").offwidth = 640
        model.visual.__getattr__("global").offheight = 480
        model.asset.add("texture", name="grid", type="2d", builtin="checker",
                        rgb1=(0.55, 0.5, 0.45), rgb2=(0.5, 0.45, 0.4), width=256, height=256)
        model.asset.add("material", name="table", texture="grid", texrepeat=(8, 8))
        self._table = model.worldbody.add(
            # a plane's third size is only its rendering grid: 0.5 m cells, not 5 cm
            "geom", name="table", type="plane", size=(1.0, 1.0, 0.5), material="table",
            contype=1, conaffinity=1, friction=(0.6, 0.005, 0.0001))
        model.worldbody.add("light", name="key", pos=(0.0, -0.6, 1.5), dir=(0.2, 0.4, -1),
                            castshadow=False)
        model.worldbody.add("light", name="fill", pos=(-1.0, 0.6, 1.2), dir=(0.6, -0.4, -1),
                            castshadow=False, diffuse=(0.4, 0.4, 0.4))
        model.worldbody.add("camera", name="overview", pos=(0.25, -0.75, 0.65),
                            xyaxes=(0.85, 0.53, 0, -0.25, 0.4, 0.88), fovy=50)

    @property
    def table(self) -> mjcf.Element:
        return self._table
