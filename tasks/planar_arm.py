"""One parametric MJCF generator for the planar arm of n equal links (dm_control swimmer style).

:func:`make_model` reads the template ``planar_arm.xml`` (one link with its hinge, capsule and
position actuator) and builds the n-link chain in code: link ``i`` is a copy of the template, placed
at the tip of link ``i−1``; the end-effector site sits at the tip of the last link and a
``framepos`` sensor called ``end_effector`` reports its position.

Physics (pinned here, documented in ``docs/results.md``):

- links of equal length ``length/n`` and mass ``mass/n`` (thin capsules), hinges about z, gravity
  perpendicular to the plane (no work), no contacts;
- every joint has a rotor inertia (``armature``, a geared motor), which keeps the coupled chain
  well conditioned: with ω = 100 rad/s the stiffest servo mode stays below ``h·ω ≈ 1.2`` at
  ``h = 2 ms`` for 2…50 links (semi-implicit Euler is stable below 2);
- position actuators ``τ_i = kp_i (u_i − q_i) − kv_i q̇_i`` with gains scaled by the inertia each
  joint drives, ``I_i = armature + Σ_{j≥i} m (L²/12 + ((j−i+½) L)²)`` (the outstretched distal
  links): ``kp_i = ω² I_i``, ``kv_i = 2 ζ ω I_i`` (servo bandwidth ω, damping ratio ζ). The
  ``implicitfast`` integrator treats the ``kv`` damping implicitly.
"""

from __future__ import annotations

import copy
import xml.etree.ElementTree as ET
from importlib import resources

import numpy as np

TEMPLATE = "planar_arm.xml"

# defaults of the via-point arms (see the module docstring)
LENGTH = 1.0  # m, whole arm
MASS = 1.0  # kg, whole arm
ARMATURE = 0.01  # kg m², per joint
OMEGA = 100.0  # rad/s, servo bandwidth (16 Hz)
ZETA = 1.0  # servo damping ratio
TIMESTEP = 0.002  # s


def _num(x: float) -> str:
    return repr(float(x))


def driven_inertia(n_links: int, *, length: float = LENGTH, mass: float = MASS,
                   armature: float = ARMATURE) -> np.ndarray:
    """``(n,)`` inertia about each joint of the outstretched distal links plus the rotor inertia."""
    L, m = length / n_links, mass / n_links
    i = np.arange(n_links)[:, None]
    j = np.arange(n_links)[None, :]
    rod = np.where(j >= i, m * (L * L / 12.0 + ((j - i + 0.5) * L) ** 2), 0.0)
    return armature + rod.sum(axis=1)


def servo_gains(n_links: int, *, omega: float = OMEGA, zeta: float = ZETA, **kw) -> tuple[np.ndarray, np.ndarray]:
    """Position-servo gains ``kp (n,)``, ``kv (n,)`` for bandwidth ``omega`` and damping ratio ``zeta``."""
    inertia = driven_inertia(n_links, **kw)
    return omega**2 * inertia, 2.0 * zeta * omega * inertia


def make_model(n_links: int, *, length: float = LENGTH, mass: float = MASS, armature: float = ARMATURE,
               omega: float = OMEGA, zeta: float = ZETA, timestep: float = TIMESTEP) -> str:
    """MJCF text of the ``n_links``-link planar arm (names: ``link_i``, ``joint_i``, actuator
    ``joint_i``, site and sensor ``end_effector``)."""
    if n_links < 1:
        raise ValueError(f"the arm needs at least one link, got {n_links}")
    for name, v in (("length", length), ("mass", mass), ("omega", omega), ("timestep", timestep)):
        if not v > 0:
            raise ValueError(f"{name} must be positive, got {v}")
    if armature < 0 or zeta < 0:
        raise ValueError(f"armature and zeta must be non-negative, got {armature}, {zeta}")
    root = ET.fromstring(resources.files(__package__).joinpath(TEMPLATE).read_text())
    root.find("option").set("timestep", _num(timestep))
    base = root.find("./worldbody/body[@name='base']")
    link_tmpl = base.find("body[@name='link_1']")
    base.remove(link_tmpl)
    actuators = root.find("actuator")
    act_tmpl = actuators.find("position")
    actuators.remove(act_tmpl)
    kp, kv = servo_gains(n_links, omega=omega, zeta=zeta, length=length, mass=mass, armature=armature)
    L = length / n_links
    parent = base
    for i in range(n_links):
        name = f"link_{i + 1}"
        body = copy.deepcopy(link_tmpl)
        body.set("name", name)
        if i:
            body.set("pos", f"{_num(L)} 0 0")
        joint = body.find("joint")
        joint.set("name", f"joint_{i + 1}")
        joint.set("armature", _num(armature))
        geom = body.find("geom")
        geom.set("name", name)
        geom.set("fromto", f"0 0 0 {_num(L)} 0 0")
        geom.set("mass", _num(mass / n_links))
        shade = 0.35 + 0.5 * i / max(1, n_links - 1)
        geom.set("rgba", f"{shade:.3f} .45 {1 - shade:.3f} 1")
        parent.append(body)
        parent = body
        act = copy.deepcopy(act_tmpl)
        act.set("name", f"joint_{i + 1}")
        act.set("joint", f"joint_{i + 1}")
        act.set("kp", _num(kp[i]))
        act.set("kv", _num(kv[i]))
        actuators.append(act)
    ET.SubElement(parent, "site", name="end_effector", pos=f"{_num(L)} 0 0", rgba="0 .6 0 1")
    ET.SubElement(root.find("sensor"), "framepos", name="end_effector", objtype="site", objname="end_effector")
    return ET.tostring(root, encoding="unicode")


def load(n_links: int, **kw):
    """Compiled :func:`make_model` (a ``mujoco.MjModel``; mujoco is imported here, not on import)."""
    import mujoco

    return mujoco.MjModel.from_xml_string(make_model(n_links, **kw))
