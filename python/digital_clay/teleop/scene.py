"""The remote site's world: a MuJoCo scene and an end effector of avatar pins.

A scene is an MJCF file of objects (``scenes/`` ships four). :func:`load` adds the **end
effector** for the local device unless the file has its own: a ``carriage`` body the
operator moves in x, y and z (a mocap body), carrying one prismatic **avatar pin** per local
pin, with the local device's rows, columns, pitch and stroke. Avatar pin ``(x, y)`` (column
``x``, row ``y``, as the device counts them) is body ``pin_Y_X`` on slide joint ``pin_Y_X``
(axis +z, position 0 at full extension, ``stroke`` fully retracted: the local pin's height),
driven by actuator ``pin_Y_X`` (its gains are set per pin: a servo or a preload). A pin's
force is the axial (vertical) force its contacts put on its body, N — what a load cell in the
pin would read at rest, and what the clay's pin renders. Row ``y`` grows along +y and column ``x``
along +x, centred on the carriage. A user's MJCF that defines these names itself is used as it
is, once its pin count and stroke match the device's.

:class:`RemoteScene` runs the scene: each avatar pin is position-controlled (a PD servo with
its force capped) towards a commanded height, or, with no command, *rests* on what is under
it with a light preload (so its height is the surface's). It reads each pin's height and force.
SI throughout: m, N, s.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

#: The shipped scenes, by name.
SCENES = {"soft-block": "soft_block.xml", "rigid-block": "rigid_block.xml",
          "soft-sphere": "soft_sphere.xml", "hinged-lid": "hinged_lid.xml"}
#: The scene's integration step unless its file sets one, s (two per 1 ms loop tick).
TIMESTEP_S = 5e-4
#: The longest integration step a scene may ask, s.
MAX_TIMESTEP_S = 1e-3
#: Where the carriage may go unless the scene says (a ``carriage_range`` numeric of six
#: values: x, y and z minimum and maximum), m.
CARRIAGE_RANGE_M = ((-0.1, 0.1), (-0.1, 0.1), (0.0, 0.25))
#: An avatar pin's moving mass, kg (its weight is compensated by its servo).
PIN_MASS_KG = 0.005
#: An avatar pin's length beyond its stroke, m: a retracted pin stays this far inside the
#: carriage's housing (which is as tall as a pin).
PIN_OVERLAP_M = 0.01
#: The servo's stiffness, N/m, and damping, N·s/m (critically damped on the pin's mass).
SERVO_STIFFNESS_N_PER_M = 2000.0
SERVO_DAMPING_N_S_PER_M = 2.0 * float(np.sqrt(SERVO_STIFFNESS_N_PER_M * PIN_MASS_KG))
#: The most an avatar pin pushes with, N (a hydraulic pin of the local device pushes ≈1 N).
MAX_FORCE_N = 2.0
#: What a resting pin presses on the surface with, N.
REST_FORCE_N = 0.01
#: A resting pin's damping, N·s/m (it settles on a soft surface without bouncing).
REST_DAMPING_N_S_PER_M = 0.3
#: The friction of an avatar pin's tip, polished (MuJoCo takes the larger of two geoms'
#: friction, so the shipped objects are given as little): a pin on a slope or on a turning lid
#: slides rather than sticks, and its probe measures the object, not the friction.
PIN_FRICTION = 0.05
#: The geom group of the effector's geoms (left out of the rays that find the object's top).
EFFECTOR_GROUP = 3
#: How long a loaded scene lets its pins come down onto the surface, s.
SETTLE_S = 1.5


#: An avatar pin's joint name: ``pin_Y_X``.
_PIN_NAME = re.compile(r"^pin_(\d+)_(\d+)$")
#: The fastest the carriage moves to where it is sent, m/s (a jump would drive the pins into
#: whatever is under them at once).
CARRIAGE_SPEED_M_PER_S = 0.05


class SceneError(ValueError):
    """A scene that cannot be loaded or does not fit the device: the message says which."""


@dataclass(frozen=True)
class Effector:
    """The avatar pins' array: the local device's ``rows``×``cols``, ``pitch_m`` centre to centre
    and ``stroke_m`` of travel; ``pin_radius_m`` is each pin's radius."""

    rows: int
    cols: int
    pitch_m: float
    stroke_m: float
    pin_radius_m: float = 0.0025

    def __post_init__(self):
        if not (1 <= self.rows <= 256 and 1 <= self.cols <= 256):
            raise SceneError(f"an effector of {self.cols}×{self.rows} pins: each side must be 1–256")
        for label, v in (("pitch", self.pitch_m), ("stroke", self.stroke_m), ("pin radius", self.pin_radius_m)):
            if not (np.isfinite(v) and 0.0 < v <= 1.0):
                raise SceneError(f"effector {label} {v} m must be a positive length up to 1 m")
        if 2 * self.pin_radius_m >= self.pitch_m:
            raise SceneError(f"pins of radius {self.pin_radius_m} m do not fit a {self.pitch_m} m pitch")

    @classmethod
    def of(cls, params: dict) -> "Effector":
        """The effector of a device whose parameters are ``params`` (``Device.params``)."""
        dev, pin = params["device"], params["pin"]
        radius = float(np.sqrt(pin["bottom_area_m2"] / np.pi))
        return cls(int(dev["rows"]), int(dev["cols"]), float(dev["pin_pitch_m"]), float(pin["stroke_m"]),
                   min(radius, 0.45 * float(dev["pin_pitch_m"])))

    def offsets(self) -> tuple[np.ndarray, np.ndarray]:
        """Each pin's (x, y) offset from the carriage's centre, m, ``(rows, cols)`` each."""
        x = (np.arange(self.cols) - (self.cols - 1) / 2.0) * self.pitch_m
        y = (np.arange(self.rows) - (self.rows - 1) / 2.0) * self.pitch_m
        return np.meshgrid(x, y)


def pin_name(x: int, y: int) -> str:
    """The MJCF name of avatar pin ``(x, y)`` (its body, joint and actuator)."""
    return f"pin_{y}_{x}"


def scene_path(scene: str | Path) -> Path:
    """The file of ``scene``: a shipped scene's name (:data:`SCENES`) or a path to an MJCF file."""
    if str(scene) in SCENES:
        return Path(str(resources.files(__package__) / "scenes" / SCENES[str(scene)]))
    path = Path(scene)
    if not path.is_file():
        raise SceneError(f"scene {str(scene)!r} is neither a shipped scene ({', '.join(SCENES)}) nor an MJCF file")
    return path


def _add_effector(root: ET.Element, eff: Effector, home_m: tuple[float, float, float]) -> None:
    """Add the carriage, its pins and their actuators to the MJCF tree ``root``."""
    world = root.find("worldbody")
    if world is None:
        raise SceneError("the scene has no <worldbody>")
    carriage = ET.SubElement(world, "body", name="carriage", mocap="true", pos=" ".join(f"{v:.6g}" for v in home_m))
    length = eff.stroke_m + PIN_OVERLAP_M
    housing = [eff.cols * eff.pitch_m / 2.0, eff.rows * eff.pitch_m / 2.0, length / 2.0]
    ET.SubElement(carriage, "geom", name="carriage_housing", type="box", size=" ".join(f"{v:.6g}" for v in housing),
                  pos=f"0 0 {length / 2.0:.6g}", contype="0", conaffinity="0", group=str(EFFECTOR_GROUP),
                  rgba="0.3 0.3 0.35 0.45")
    actuators = root.find("actuator")
    if actuators is None:
        actuators = ET.SubElement(root, "actuator")
    ox, oy = eff.offsets()
    half = length / 2.0
    for y in range(eff.rows):
        for x in range(eff.cols):
            name = pin_name(x, y)
            # At joint position 0 the tip is a stroke below the carriage; at a stroke it is level with it.
            body = ET.SubElement(carriage, "body", name=name, pos=f"{ox[y, x]:.6g} {oy[y, x]:.6g} {-eff.stroke_m:.6g}")
            ET.SubElement(body, "joint", name=name, type="slide", axis="0 0 1", limited="true",
                          range=f"0 {eff.stroke_m:.6g}", damping="0", armature="0")
            ET.SubElement(body, "geom", name=f"{name}_geom", type="cylinder",
                          size=f"{eff.pin_radius_m:.6g} {half:.6g}", pos=f"0 0 {half:.6g}",
                          mass=f"{PIN_MASS_KG:.6g}", rgba="0.8 0.8 0.85 1", friction=f"{PIN_FRICTION:g} 0.005 0.0001",
                          group=str(EFFECTOR_GROUP))
            # A PD servo in MuJoCo itself (force = gain·ctrl + bias₀ + bias₁·q + bias₂·q̇), so the
            # scene steps without Python in between; RemoteScene sets the gains per pin.
            ET.SubElement(actuators, "general", name=name, joint=name, gaintype="fixed", biastype="affine",
                          gainprm="0", biasprm="0 0 0", forcelimited="true",
                          forcerange=f"{-MAX_FORCE_N:.6g} {MAX_FORCE_N:.6g}")


def _numeric(model, name: str, size: int) -> np.ndarray | None:
    import mujoco

    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    if i < 0:
        return None
    adr, n = model.numeric_adr[i], model.numeric_size[i]
    if n != size:
        raise SceneError(f"the scene's numeric {name!r} has {n} values; it needs {size}")
    return np.array(model.numeric_data[adr:adr + n], dtype=float)


class RemoteScene:
    """A loaded scene with its effector (use :func:`load`)."""

    def __init__(self, model, effector: Effector, name: str):
        import mujoco

        self.mujoco = mujoco
        self.model = model
        self.data = mujoco.MjData(model)
        self.effector = effector
        self.name = name
        rows, cols = effector.rows, effector.cols
        ids = np.empty((rows, cols), dtype=int)
        actuator = np.empty((rows, cols), dtype=int)
        for y in range(rows):
            for x in range(cols):
                n = pin_name(x, y)
                j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)
                a = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n)
                if min(j, a) < 0:
                    missing = [what for what, i in (("joint", j), ("actuator", a)) if i < 0]
                    raise SceneError(f"the scene's effector has no {' or '.join(missing)} for pin ({x}, {y}) "
                                     f"(named {n!r})")
                if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_SLIDE:
                    raise SceneError(f"joint {n!r} must be a slide joint")
                axis = model.jnt_axis[j]
                if not np.allclose(axis, (0.0, 0.0, 1.0), atol=1e-6):
                    raise SceneError(f"joint {n!r} slides along {np.round(axis, 3).tolist()}; an avatar pin slides "
                                     "along +z of its carriage")
                if (model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT or model.actuator_trnid[a][0] != j
                        or model.actuator_gaintype[a] != mujoco.mjtGain.mjGAIN_FIXED
                        or model.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_AFFINE
                        or model.actuator_dyntype[a] != mujoco.mjtDyn.mjDYN_NONE
                        or abs(model.actuator_gear[a][0] - 1.0) > 1e-9):
                    raise SceneError(f"actuator {n!r} must be a <general> on joint {n!r} with gaintype fixed, "
                                     "biastype affine, no dynamics and gear 1 (its gains are set per pin)")
                lo, hi = model.jnt_range[j]
                if not (model.jnt_limited[j] and abs(lo) < 1e-9 and abs(hi - effector.stroke_m) < 1e-6):
                    raise SceneError(f"joint {n!r} travels [{lo:g}, {hi:g}] m; the device's pins travel "
                                     f"[0, {effector.stroke_m:g}] m")
                ids[y, x], actuator[y, x] = j, a
        self._qpos = model.jnt_qposadr[ids].ravel()
        self._qvel = model.jnt_dofadr[ids].ravel()
        self._ctrl = actuator.ravel()
        #: Each body's avatar pin (flat index), -1 for the rest: a contact's geom names its pin.
        self._pin_of_body = np.full(model.nbody, -1, dtype=int)
        self._pin_of_body[model.jnt_bodyid[ids.ravel()]] = np.arange(rows * cols)
        self._force_out = np.zeros(6)
        carriage = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "carriage")
        if carriage < 0 or model.body_mocapid[carriage] < 0:
            raise SceneError("the scene's effector needs a mocap body named 'carriage'")
        self._mocap = int(model.body_mocapid[carriage])
        self._carriage_body = carriage
        #: Where the carriage is going, m.
        self.carriage_goal_m = np.array(self.data.mocap_pos[self._mocap], dtype=float)
        rng = _numeric(model, "carriage_range", 6)
        self.carriage_range = (tuple((float(rng[2 * i]), float(rng[2 * i + 1])) for i in range(3))
                               if rng is not None else CARRIAGE_RANGE_M)
        weight = np.array([model.body_subtreemass[model.jnt_bodyid[j]] for j in ids.ravel()]) * -model.opt.gravity[2]
        #: Each pin's weight, N, which its servo carries.
        self.weight_n = weight
        n = rows * cols
        #: Each pin's commanded height, m (NaN: resting on the surface).
        self.command_m = np.full(n, np.nan)
        self.rest_force_n = np.full(n, REST_FORCE_N)
        # The pins start retracted and come down onto whatever is under them.
        self.data.qpos[self._qpos] = effector.stroke_m
        self._set_servos()
        mujoco.mj_forward(model, self.data)

    # --- the carriage ----------------------------------------------------------------------

    @property
    def carriage_m(self) -> tuple[float, float, float]:
        """Where the carriage is, m (its frame: the pins' bases, centred)."""
        x, y, z = self.data.mocap_pos[self._mocap]
        return float(x), float(y), float(z)

    def move_carriage(self, x: float, y: float, z: float, at_once: bool = False) -> None:
        """Send the carriage to ``(x, y, z)`` m: it goes there in a straight line at
        :data:`CARRIAGE_SPEED_M_PER_S` as the scene steps (``at_once``: there now). A position
        outside the scene's range is refused with the range."""
        for axis, v, (lo, hi) in zip("xyz", (x, y, z), self.carriage_range):
            if not (np.isfinite(v) and lo <= v <= hi):
                raise SceneError(f"carriage {axis} = {v} m is outside the scene's range [{lo:g}, {hi:g}] m")
        self.carriage_goal_m = np.array([x, y, z], dtype=float)
        if at_once:
            self.data.mocap_pos[self._mocap] = self.carriage_goal_m
            # MuJoCo's reset (after an instability) puts a mocap body back where its model has it.
            self.model.body_pos[self._carriage_body] = self.carriage_goal_m

    # --- the pins --------------------------------------------------------------------------

    @property
    def pins(self) -> int:
        """The number of avatar pins."""
        return self._qpos.size

    def heights(self) -> np.ndarray:
        """Every avatar pin's height, m, ``(rows, cols)`` (0 fully extended, a stroke retracted;
        the joint limit's soft give is clipped off)."""
        q = self.data.qpos[self._qpos].reshape(self.effector.rows, self.effector.cols)
        return np.clip(q, 0.0, self.effector.stroke_m)

    def forces(self) -> np.ndarray:
        """The axial force on every pin, N, ``(rows, cols)``: the vertical part of every contact
        force on the pin's body (up, positive), summed. On a slope it is less than the normal
        force, by the slope's cosine: it is the force the pin's axis carries."""
        m, d = self.model, self.data
        out = np.zeros(self.pins)
        n = d.ncon
        if n == 0:
            return out.reshape(self.effector.rows, self.effector.cols)
        con = d.contact
        b1, b2 = self._pin_of_body[m.geom_bodyid[con.geom1[:n]]], self._pin_of_body[m.geom_bodyid[con.geom2[:n]]]
        pin = np.where(b1 >= 0, b1, b2)
        keep = (pin >= 0) & ~((b1 >= 0) & (b2 >= 0)) & (con.efc_address[:n] >= 0)
        if not keep.any():
            return out.reshape(self.effector.rows, self.effector.cols)
        idx = np.flatnonzero(keep)
        force = np.zeros((idx.size, 3))
        if m.opt.cone == self.mujoco.mjtCone.mjCONE_ELLIPTIC:
            # An elliptic cone's constraint rows are the force in the contact's frame.
            adr, dim = con.efc_address[idx], con.dim[idx]
            for axis in range(3):
                force[:, axis] = np.where(dim > axis, d.efc_force[adr + np.minimum(axis, dim - 1)], 0.0)
        else:
            for row, i in enumerate(idx):
                self.mujoco.mj_contactForce(m, d, int(i), self._force_out)
                force[row] = self._force_out[:3]
        # The frame's rows are the contact's axes (normal first): the world z of the force.
        frames = con.frame[idx].reshape(-1, 3, 3)
        world_z = np.einsum("ka,ka->k", frames[:, :, 2], force)
        np.add.at(out, pin[idx], np.abs(world_z))
        return out.reshape(self.effector.rows, self.effector.cols)

    def speeds(self) -> np.ndarray:
        """Every pin's speed, m/s (positive up), ``(rows, cols)``."""
        return self.data.qvel[self._qvel].reshape(self.effector.rows, self.effector.cols).copy()

    def command(self, heights_m: np.ndarray) -> None:
        """Each pin's commanded height, m, ``(rows, cols)`` or flat; NaN rests the pin on the
        surface. Heights are clipped to the stroke."""
        h = np.asarray(heights_m, dtype=float).ravel()
        if h.size != self.pins:
            raise SceneError(f"{h.size} pin commands for {self.pins} avatar pins")
        self.command_m = np.where(np.isnan(h), np.nan, np.clip(h, 0.0, self.effector.stroke_m))
        self._set_servos()

    def _set_servos(self) -> None:
        """Each pin's actuator as its command asks: tracking ``kp·(target − q) − kv·q̇``, or
        resting ``−rest force − c·q̇``; both carry the pin's weight, and MuJoCo caps the total."""
        rest = np.isnan(self.command_m)
        m, a = self.model, self._ctrl
        m.actuator_gainprm[a, 0] = np.where(rest, 0.0, SERVO_STIFFNESS_N_PER_M)
        m.actuator_biasprm[a, 0] = self.weight_n - np.where(rest, self.rest_force_n, 0.0)
        m.actuator_biasprm[a, 1] = np.where(rest, 0.0, -SERVO_STIFFNESS_N_PER_M)
        m.actuator_biasprm[a, 2] = -np.where(rest, REST_DAMPING_N_S_PER_M, SERVO_DAMPING_N_S_PER_M)
        m.actuator_forcerange[a, 0] = self.weight_n - MAX_FORCE_N
        m.actuator_forcerange[a, 1] = self.weight_n + MAX_FORCE_N
        self.data.ctrl[a] = np.where(rest, 0.0, self.command_m)

    def step(self, seconds: float) -> None:
        """Advance the scene ``seconds`` (whole integration steps), the carriage on its way."""
        steps = max(1, int(round(seconds / self.model.opt.timestep)))
        pos = self.data.mocap_pos[self._mocap]
        if not np.array_equal(pos, self.carriage_goal_m):
            # On its way: a millimetre-sized leg at a time, so the pins follow it.
            dt = self.model.opt.timestep
            per_leg = max(1, int(round(1e-3 / dt)))
            while steps > 0:
                n = min(per_leg, steps)
                gap = self.carriage_goal_m - pos
                reach = CARRIAGE_SPEED_M_PER_S * n * dt
                distance = float(np.linalg.norm(gap))
                pos[:] = self.carriage_goal_m if distance <= reach else pos + gap * (reach / distance)
                self.mujoco.mj_step(self.model, self.data, nstep=n)
                steps -= n
                if np.array_equal(pos, self.carriage_goal_m):
                    break
        if steps > 0:
            self.mujoco.mj_step(self.model, self.data, nstep=steps)

    @property
    def time_s(self) -> float:
        """The scene's time, s."""
        return float(self.data.time)

    # --- what the UI draws ---------------------------------------------------------------------

    def geometry(self) -> list[dict]:
        """Every drawable geom: name, type (box, sphere, cylinder, capsule, plane, ellipsoid), size
        (MuJoCo's half-sizes, m), colour (RGBA 0–1, its material's if it has one) and the avatar
        pin ``[x, y]`` it belongs to (or None); with :meth:`poses` a client can draw the scene.
        Meshes and height fields are left out."""
        m, mj = self.model, self.mujoco
        kinds = {mj.mjtGeom.mjGEOM_BOX: "box", mj.mjtGeom.mjGEOM_SPHERE: "sphere",
                 mj.mjtGeom.mjGEOM_CYLINDER: "cylinder", mj.mjtGeom.mjGEOM_CAPSULE: "capsule",
                 mj.mjtGeom.mjGEOM_PLANE: "plane", mj.mjtGeom.mjGEOM_ELLIPSOID: "ellipsoid"}
        out = []
        for g in range(m.ngeom):
            kind = kinds.get(int(m.geom_type[g]))
            rgba = m.mat_rgba[m.geom_matid[g]] if m.geom_matid[g] >= 0 else m.geom_rgba[g]
            if kind is None or rgba[3] == 0.0:
                continue  # meshes and height fields are not drawn
            size = [float(v) for v in m.geom_size[g]]
            if kind == "plane":  # an infinite plane (size 0) is drawn as a floor of the carriage's range
                span = max(abs(v) for r in self.carriage_range[:2] for v in r) + 0.05
                size = [v if v > 0 else span for v in size]
            pin = int(self._pin_of_body[m.geom_bodyid[g]])
            out.append({"id": g, "name": mj.mj_id2name(m, mj.mjtObj.mjOBJ_GEOM, g) or f"geom{g}", "type": kind,
                        "size": size, "rgba": [float(v) for v in rgba],
                        "pin": [pin % self.effector.cols, pin // self.effector.cols] if pin >= 0 else None})
        return out

    def poses(self, ids: list[int]) -> np.ndarray:
        """The world positions (m) and orientations (quaternions w, x, y, z) of geoms ``ids``,
        ``(len(ids), 7)``."""
        out = np.empty((len(ids), 7))
        for i, g in enumerate(ids):
            out[i, :3] = self.data.geom_xpos[g]
            self.mujoco.mju_mat2Quat(out[i, 3:], self.data.geom_xmat[g])
        return out


def load(scene: str | Path, effector: Effector, home_m: tuple[float, float, float] | None = None) -> RemoteScene:
    """Load ``scene`` (a shipped name or an MJCF path) for ``effector``. The carriage starts at
    ``home_m`` or the scene's ``carriage_home`` numeric (three values, m) or centred, a pin at
    mid-stroke 5 mm above the object's top. A malformed file raises :class:`SceneError` with
    MuJoCo's message; an effector that does not match the device is refused with both sizes."""
    import mujoco

    path = scene_path(scene)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise SceneError(f"scene {path.name}: not well-formed XML ({e})") from None
    if root.tag != "mujoco":
        raise SceneError(f"scene {path.name}: the root element is <{root.tag}>, MJCF needs <mujoco>")
    has_own = any(b.get("name") == "carriage" for b in root.iter("body"))
    if not has_own:
        _add_effector(root, effector, home_m or (0.0, 0.0, 0.0))
    option = root.find("option")
    if option is None:
        option = ET.Element("option")
        root.insert(0, option)
    option.set("timestep", option.get("timestep", f"{TIMESTEP_S:g}"))
    # Elliptic friction cones keep a contact's normal stiffness independent of its friction
    # (with pyramidal ones a low-friction soft contact turns stiff).
    option.set("cone", option.get("cone", "elliptic"))
    # Relative file references (meshes, includes) resolve from the scene's own folder.
    compiler = root.find("compiler")
    if compiler is None:
        compiler = ET.SubElement(root, "compiler")
    compiler.set("meshdir", compiler.get("meshdir", str(path.parent)))
    compiler.set("texturedir", compiler.get("texturedir", str(path.parent)))
    try:
        model = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    except ValueError as e:
        raise SceneError(f"scene {path.name}: MuJoCo could not load it: {e}") from None
    if not (0.0 < model.opt.timestep <= MAX_TIMESTEP_S):
        raise SceneError(f"scene {path.name}: timestep {model.opt.timestep:g} s; at most {MAX_TIMESTEP_S:g} s is allowed")
    if has_own:
        count = sum(1 for j in range(model.njnt)
                    if _PIN_NAME.match(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or ""))
        if count != effector.rows * effector.cols:
            raise SceneError(f"scene {path.name} has {count} avatar pins; this device has "
                             f"{effector.rows * effector.cols} ({effector.cols}×{effector.rows})")
    out = RemoteScene(model, effector, path.stem)
    home = home_m or (tuple(float(v) for v in h) if (h := _numeric(model, "carriage_home", 3)) is not None
                      else _default_home(out))
    out.move_carriage(*home, at_once=True)
    mujoco.mj_forward(model, out.data)
    out.step(SETTLE_S)
    return out


def _default_home(scene: RemoteScene) -> tuple[float, float, float]:
    """Centred, high enough that a pin at mid-stroke stops 5 mm above the tallest object under
    the pins (found by casting a ray down at every pin): resting, the pins reach down onto it
    just past mid-stroke."""
    mj, m, d = scene.mujoco, scene.model, scene.data
    ox, oy = scene.effector.offsets()
    top = 0.0
    geomid = np.zeros(1, dtype=np.int32)
    groups = np.array([g != EFFECTOR_GROUP for g in range(6)], dtype=np.uint8)
    carriage = mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, "carriage")
    for x, y in zip(ox.ravel(), oy.ravel()):
        dist = mj.mj_ray(m, d, np.array([x, y, 1.0]), np.array([0.0, 0.0, -1.0]), groups, 1, carriage, geomid)
        if dist >= 0 and mj.mj_id2name(m, mj.mjtObj.mjOBJ_GEOM, int(geomid[0])) != "floor":
            top = max(top, 1.0 - dist)
    return 0.0, 0.0, top + scene.effector.stroke_m / 2.0 + 0.005


def probe_stiffness(scene: RemoteScene, pin: tuple[int, int], depths_m: tuple[float, ...] = (0.5e-3, 1e-3, 2e-3, 3e-3, 4e-3),
                    settle_s: float = 0.3) -> dict:
    """The object's effective stiffness under avatar pin ``pin``, measured in the scene: the pin
    rests on the surface, then is driven ``depths_m`` below where it rested, each held
    ``settle_s``; the stiffness is the slope of the tip's force against its height (least
    squares, over the samples below the servo's force cap), N/m — infinite if the object holds
    the pin's full force within the first depths. Returns the stiffness, the fit's R², the
    samples and the surface height; a pin with nothing under it raises :class:`SceneError`. The
    scene is left with every pin resting."""
    x, y = pin
    i = y * scene.effector.cols + x
    rest = np.full(scene.pins, np.nan)
    scene.command(rest)
    scene.step(settle_s)
    surface = float(scene.heights().ravel()[i])
    heights, forces = [], []
    for d in depths_m:
        command = rest.copy()
        command[i] = surface - d
        scene.command(command)
        scene.step(settle_s)
        heights.append(float(scene.heights().ravel()[i]))
        forces.append(float(scene.forces().ravel()[i]))
    scene.command(rest)
    scene.step(settle_s)
    h, f = np.array(heights), np.array(forces)
    if not (f > 2 * REST_FORCE_N).any():
        raise SceneError(f"pin {pin}: nothing under it holds it (no force driven {depths_m[-1] * 1e3:g} mm down)")
    out = {"surface_m": surface, "heights_m": heights, "forces_n": forces}
    # A sample at the servo's force cap says only that the object holds more.
    keep = f < 0.9 * MAX_FORCE_N
    if keep.sum() < 2 or np.ptp(h[keep]) < 1e-9:
        # The object holds the pin's full force within the first depths: stiffer than the probe tells.
        return {**out, "stiffness_n_per_m": float("inf"), "r2": float("nan")}
    h, f = h[keep], f[keep]
    slope, intercept = np.polyfit(h, f, 1)
    residual = f - (slope * h + intercept)
    r2 = 1.0 - float(np.sum(residual ** 2) / max(np.sum((f - f.mean()) ** 2), 1e-30))
    return {**out, "stiffness_n_per_m": float(-slope), "r2": r2}
