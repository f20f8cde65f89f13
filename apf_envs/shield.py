"""The APF shields: avoidance torques tau_avoid = -dW/dq, W = sum of eq. (7) over guarded pairs.

``APFShield`` is the paper's method: one avoidance function per pair of bodies, with
the shape- and orientation-aware safe distance r of eq. (10) (for rounded bodies, the cores'
with the radii added: ``safe_distance.safe_distance``'s radii; a link against a circle,
``safe_distance.circle_safe_distance``). ``SphereShield`` is the
traditional comparison: every link covered by spheres (Table I counts, covering
radii), one avoidance function per pair of spheres with r = r_a + r_b, and the exact
distance from a sphere centre to an obstacle (its core's less its rounding radius).

Both take per-arm ``Kinematics`` with any leading batch axes and return a
``ShieldOutput``. Their ``evaluate`` runs the compiled kernel's own code for their family
(``kernel.shield_batch``: ``_apf`` or ``_spheres``, then J^T F + G^T T of eq. (6b) by
``_wrench``, every term evaluated, none culled), the code the envs step with, so eq. (6b)
is written once; the plain numpy implementation it replaced is the tests' oracle
(``tests/oracle/shield.py``).

The shield protocol
-------------------
Every shield class (``Shield`` is a base to subclass; any class with these members does)
has:

- ``name`` (str): the name it is registered under (``EnvConfig(shield=name)``).
- ``family`` (str, one of ``FAMILIES``, or ``FILTER``): which compiled evaluation ``apf_envs.kernel``
  runs for it: ``"apf"``, eq. (7) over the eq. (10) body pairs of ``Scene.pairs()``
  (in that order), or ``"spheres"``, eq. (7) over sphere pairs (every sphere of link a
  against every sphere of link b, a-major, for each link pair of ``Scene.pairs()`` in
  order, then every sphere of a link guarded against an obstacle). The compiled
  evaluation must equal ``evaluate`` (the built-ins' ``evaluate`` is the compiled one; the
  tests hold it to the numpy oracle at 1e-12).
  Or ``"filter"``: no compiled evaluation; the kernel runs without a shield and the envs
  call the shield's ``filter(q, dq, u_ref) -> (u, info)`` once per control period on the
  motor torque the policy asks for (torque mode only; ``apf_envs.cbf.CBFShield``, ``"cbf"``).
- ``certifies`` (bool): whether ``certified_floor`` holds for it (True for potential
  fields whose W is a sum of eq. (7)); with False the envs report ``certified_floor``
  ``-inf`` and ``info["certificate"]`` "none" (``certificate_holds`` False: nothing certified).
- ``__init__(scene)``: built from the ``Scene``.
- ``evaluate(kins) -> ShieldOutput``: the evaluation at per-arm ``Kinematics`` (the
  built-ins': the kernel's, ``kernel.shield_batch``); a shield whose compiled family reads the
  velocities (``kernel_data()["damping"]``) takes them too, ``evaluate(kins, dq)``.
- ``n_pairs`` (int), ``pair_name(k) -> str``, ``pair_bodies`` ((n_pairs, 2) global body
  indices): the guarded terms, in the order of ``ShieldOutput.gap`` (``Shield``'s: the scene
  pairs, ``Scene.pairs()``).
- ``kernel_data() -> dict``: what the compiled family needs, plain arrays and floats
  (keys ``KERNEL_DATA[family]``): ``rho``, the avoidance range [m], for both families
  (``"apf"`` may add ``damping``, the gap-rate damper's c_0 [N s/m], a term that reads the
  velocities: ``DampedAPFShield``);
  for ``"spheres"`` also ``sphere_link`` (S,) int, ``sphere_offset`` (S,) [m] along the
  link axis from its centre, ``sphere_radius`` (S,) [m], ``sphere_pairs`` (P_ss, 2) int
  sphere indices and ``sphere_obstacle_pairs`` (P_so, 2) int (sphere, obstacle index).
- ``certified_floor(r, V_bar)``: the clearance floor (DESIGN.md section 3) a bound
  ``V <= V_bar`` [J] on every avoidance function certifies, for terms of safe distance r [m].
  The envs compute it compiled, as eq. (7)'s floor with ``kernel_data()["rho"]``
  (``safety.certified_floor``): a shield that certifies must certify that one.

The built-ins also have ``rho`` (default: the scene's ``rho``; a subclass may set its own
as a class attribute), used by ``kernel_data`` (so by their evaluation) and
``certified_floor``, and ``description``, the short phrase the env manual lists.

The registry
------------
``register_shield(name, cls)`` adds a shield class; ``SHIELDS`` is a read-only, live view
of the registry (name -> class), ``shield_names()`` its names; ``make_shield(scene, name)``
builds one. The built-ins ``"apf"`` and ``"spheres"`` (``BUILTIN_SHIELDS``, one per family) and
``"apf_damped"`` (``VARIANTS``) are registered at import. The
registry is per process: register a shield before making envs (in every worker process
of an async vector env).
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from . import kernel
from ._registry import Registry
from .dynamics import Kinematics, body_poses, forward_kinematics
from .safe_distance import safe_distance
from .safety import certified_floor
from .scene import Scene

__all__ = ["APFShield", "BUILTIN_SHIELDS", "DampedAPFShield", "FAMILIES", "FILTER", "KERNEL_DATA",
           "REQUIRED_ATTRIBUTES", "REQUIRED_METHODS", "SHIELDS", "Shield", "ShieldOutput", "SphereShield", "VARIANTS",
           "avoidance_potential", "make_shield", "register_shield", "shield_names", "sphere_cover",
           "unregister_shield"]

# The compiled evaluations apf_envs.kernel has, and the kernel_data() keys each one reads.
FAMILIES = ("apf", "spheres")
FILTER = "filter"  # the family of a shield that filters the policy's torque instead (module docstring)
KERNEL_DATA = {"apf": ("rho",), FILTER: ("rho",),
               "spheres": ("rho", "sphere_link", "sphere_offset", "sphere_radius", "sphere_pairs",
                           "sphere_obstacle_pairs")}
REQUIRED_ATTRIBUTES = {"name": str, "family": str, "certifies": bool}
REQUIRED_METHODS = ("evaluate", "kernel_data", "certified_floor", "pair_name")
REQUIRED_PROPERTIES = ("n_pairs", "pair_bodies")


def avoidance_potential(D, r, rho):
    """Eq. (7): V = (min{0, (D^2 - (r + rho)^2) / (D^2 - r^2)})^2 and its partials.

    D: (...) centre distance [m]; r: (...) safe distance [m]; rho: avoidance range [m].
    Returns (V, dV/dD, dV/dr). V = 0 for D >= r + rho and grows without bound as D -> r+.
    Only meaningful for D > r: for D <= r the min{0, .} is zero again (DESIGN.md 2c), which
    is why the integrators never accept such a state. The kernel's ``_potential`` over the
    batch (the oracle: ``tests/oracle/shield.py``).
    """
    D, r, rho = (np.asarray(a, dtype=float) for a in (D, r, rho))
    batch = np.broadcast_shapes(D.shape, r.shape, rho.shape)
    flat = [np.ascontiguousarray(np.broadcast_to(a, batch).reshape(-1)) for a in (D, r, rho)]
    out = np.empty((flat[0].shape[0], 3))
    with np.errstate(all="ignore"):  # D = r: inf or NaN, as the formula gives (never an accepted state)
        kernel.potential_batch(*flat, out)
    return tuple(out[:, k].reshape(batch)[()] for k in range(3))  # [()]: a scalar for scalar input


class ShieldOutput(NamedTuple):
    """potential: (...) W [J]; torque: (..., nq) tau_avoid [N m], all arms concatenated;
    gap: (..., P) D - r of every guarded pair [m] (> 0 is safe); r: (..., P) the safe
    distance r of every guarded pair [m]; active: (...) number of pairs with V > 0, the APF
    terms that contribute (at D > r, every pair inside its avoidance range r + rho)."""

    potential: np.ndarray
    torque: np.ndarray
    gap: np.ndarray
    r: np.ndarray
    active: np.ndarray


class Shield:
    """A base for shields (the protocol of the module docstring): body poses, incidence of
    pair sides on links, the torque mapping, ``rho`` and the eq. (7) certificate.

    ``rho`` [m]: the avoidance range of eq. (7); None (the default) takes the scene's."""

    name = "base"
    family: str | None = None  # a concrete shield names its compiled family (FAMILIES)
    certifies = True
    rho: float | None = None
    description = ""

    def __init__(self, scene: Scene):
        if not isinstance(scene, Scene):
            raise ValueError(f"a shield needs a Scene, got {type(scene).__name__}")
        self.scene = scene
        rho = scene.rho if self.rho is None else self.rho
        if not (isinstance(rho, (int, float, np.floating)) and math.isfinite(rho) and rho > 0):
            raise ValueError(f"{type(self).__name__}.rho must be a finite number > 0 [m], got {rho!r}")
        self.rho = float(rho)
        self.body_pairs = scene.pairs()

    def kinematics(self, q) -> list[Kinematics]:
        return [forward_kinematics(arm, qi) for arm, qi in zip(self.scene.arms, self.scene.split(q))]

    def body_poses(self, kins: Sequence[Kinematics]) -> tuple[np.ndarray, np.ndarray]:
        """centers (..., n_bodies, 2) and angles (..., n_bodies): links in arm order, then obstacles
        (``dynamics.body_poses``)."""
        return body_poses(self.scene, kins)

    def _compiled(self, kins: Sequence[Kinematics], dq=None) -> ShieldOutput:
        """``evaluate`` by the kernel (``kernel.shield_batch``, this shield's family and
        ``kernel_data()``), over the leading batch axes of kins. The kernel model is packed on
        the first call; q is recovered from the link angles (q_1 = phi_1, q_j = phi_j - phi_{j-1}),
        from which the kernel's kinematics gives back the same angles, bit for bit. dq: (..., nq)
        joint velocities [rad/s] for a shield with velocity terms (``DampedAPFShield``), broadcast
        against the batch; None: at rest."""
        packed = self.__dict__.get("_packed")
        if packed is None:
            scene = self.scene
            model, n_gap, _ = kernel.pack(scene, self, np.zeros(scene.nq), np.zeros(scene.nq))
            inner = np.setdiff1d(np.arange(scene.nq), model.arm_start[:-1])  # joints after each arm's first
            packed = self._packed = (model, kernel.world_of(scene, model, 1), n_gap,
                                     kernel.scratch_size(scene.nq, max(scene.dofs), n_gap), scene.dofs, inner)
        model, world, n_gap, size, dofs, inner = packed
        angles = [np.asarray(k.angles, dtype=float) for k in kins]
        if [a.shape[-1:] for a in angles] != [(n,) for n in dofs]:
            raise ValueError(f"evaluate needs one Kinematics per arm, of {dofs} links, got "
                             f"{[a.shape[-1:] for a in angles]}")
        batch = np.broadcast_shapes(*(a.shape[:-1] for a in angles))
        phi = np.concatenate([a if a.shape[:-1] == batch else np.broadcast_to(a, batch + a.shape[-1:])
                              for a in angles], axis=-1)
        nq = phi.shape[-1]
        Q = np.array(phi.reshape(-1, nq))
        Q[:, inner] -= phi.reshape(-1, nq)[:, inner - 1]
        N = Q.shape[0]
        DQ = np.zeros((N, nq)) if dq is None else np.array(np.broadcast_to(
            np.asarray(dq, dtype=float), batch + (nq,)).reshape(N, nq))
        out = kernel.ShieldOut(np.empty(N), np.empty((N, nq)), np.empty((N, n_gap)), np.empty((N, n_gap)),
                               np.empty(N, dtype=np.int64), np.empty(N))
        kernel.shield_batch(model, world, Q, DQ, np.empty(size), out)
        return ShieldOutput(out.W.reshape(batch)[()], out.TAU.reshape(batch + (nq,)), out.GAP.reshape(batch + (n_gap,)),
                            out.RR.reshape(batch + (n_gap,)), out.ACTIVE.reshape(batch)[()])

    def __call__(self, q, dq=None) -> ShieldOutput:
        """``evaluate`` at configurations q (..., nq) [rad] (and joint velocities dq, for a shield
        that reads them: ``evaluate(kins, dq)``)."""
        kins = self.kinematics(np.asarray(q, dtype=float))
        return self.evaluate(kins) if dq is None else self.evaluate(kins, dq)

    def evaluate(self, kins: Sequence[Kinematics]) -> ShieldOutput:  # pragma: no cover - abstract
        raise NotImplementedError

    # The terms: by default the scene's guarded body pairs (``Scene.pairs``), as the APF and the
    # CBF-QP shields have them; a shield with other terms (the sphere cover) overrides all three.
    @property
    def n_pairs(self) -> int:
        """Number of guarded pairs (avoidance functions) this shield evaluates."""
        return len(self.body_pairs)

    def pair_name(self, index: int) -> str:
        return self.scene.pair_name(self.body_pairs[index])

    @property
    def pair_bodies(self) -> np.ndarray:
        """(n_pairs, 2) global body indices (``Scene.body_names``) of the two sides of every
        guarded term, in the order of ``ShieldOutput.gap``."""
        return self.body_pairs

    def kernel_data(self) -> dict:
        """What the compiled family needs (``KERNEL_DATA[self.family]``): here ``rho`` [m]."""
        return {"rho": self.rho}

    def certified_floor(self, r, V_bar):
        """The clearance floor [m], shape of r, that ``V <= V_bar`` [J] certifies for terms of safe
        distance r (..., P) [m] (DESIGN.md section 3, from eq. (7) with this shield's rho):
        ``safety.certified_floor(r, self.rho, V_bar)``."""
        return certified_floor(r, self.rho, V_bar)


class APFShield(Shield):
    """The paper's shield: eq. (6b) summed as in (6a), with r of eq. (10), over every guarded
    body pair of the scene (``Scene.pairs``); every pair takes the envelope of its rounded bodies
    (``safe_distance``'s radii, ``apf_envs.shapes``: a circular obstacle, ``circle_safe_distance``)."""

    name = "apf"
    family = "apf"
    description = "eq. (10)"

    def __init__(self, scene: Scene):
        super().__init__(scene)
        sizes = scene.body_sizes()
        a, b = self.body_pairs.T
        self._a, self._b = a, b
        self._size_a, self._size_b = sizes[a], sizes[b]
        radii = scene.body_radii()  # rounded bodies (apf_envs.shapes)
        self._rad_a, self._rad_b = radii[a], radii[b]

    def clearance(self, kins: Sequence[Kinematics]) -> tuple[np.ndarray, np.ndarray]:
        """(D - r, r) of every guarded pair, (..., P) [m], with r of eq. (10): the audit an
        env runs whatever shield acts, at the cost of r alone (no gradients, no torques)."""
        centers, angles = self.body_poses(kins)
        pa, pb = centers[..., self._a, :], centers[..., self._b, :]
        r = safe_distance(pa, angles[..., self._a], self._size_a, pb, angles[..., self._b], self._size_b,
                          eps=self.scene.eps, delta=self.scene.delta, radius_a=self._rad_a, radius_b=self._rad_b)
        return np.linalg.norm(pb - pa, axis=-1) - r, r

    def evaluate(self, kins: Sequence[Kinematics], dq=None) -> ShieldOutput:
        """Eq. (6b) over the guarded pairs at kins (per-arm ``Kinematics``, any leading batch
        axes), by the kernel (``kernel.shield_batch``; every pair evaluated, none culled); dq
        (..., nq) [rad/s]: the joint velocities, read by a subclass with velocity terms
        (``DampedAPFShield``; the paper's shield has none)."""
        return self._compiled(kins, dq)


class DampedAPFShield(APFShield):
    """The paper's shield plus a gap-rate damper on every pair in range (not in the paper): with
    g = D - r a pair's gap (eq. (10)'s r), the generalized force -c(g) min(dg/dt, 0) dg/dx on
    both bodies, c(g) = c_0 (1 - g / rho)^2 for g < rho (0 beyond, C^1 at the range's edge), so
    an approach is braked where the barrier rises, before eq. (7)'s torque has to grow large, and
    a separation is left alone (a symmetric damper fought the barrier's push, measured). The
    shield reads the state, not the configuration alone: dg/dt needs the link velocities
    (``kernel.dynamics._velocities``; obstacles are at rest).

    Why the certificate is unchanged: the damper's power is -sum c(g) min(dg/dt, 0)^2 <= 0
    exactly (its force is a non-negative multiple of the gradient of g where g falls, applied at
    the points whose velocities give dg/dt), so it only removes energy; L = KE + W (+ PE) still rises only
    by the work the policy supplies, W <= L stays bounded by the same energy bound, and
    ``certified_floor`` is eq. (7)'s with this rho. The kernel adds the damper's power to the
    supplied energy (``_accel``), so its energy balance stays exact. This holds at the shield's
    estimated q too (its torque is J(q_hat)^T F, its rate J(q_hat) dq: the power is the same
    square), but needs dq as the plant moves.

    ``damping`` c_0 [N s/m] (a class attribute; a subclass may set its own): finite and > 0."""

    name = "apf_damped"
    description = "eq. (10) with a gap-rate damper"
    damping = 640.0

    def __init__(self, scene: Scene):
        super().__init__(scene)
        c0 = self.damping
        if not (isinstance(c0, (int, float, np.floating)) and math.isfinite(c0) and c0 > 0):
            raise ValueError(f"{type(self).__name__}.damping must be a finite number > 0 [N s/m], got {c0!r}")
        self.damping = float(c0)

    def kernel_data(self) -> dict:
        """``rho`` [m] and ``damping`` c_0 [N s/m]."""
        return {"rho": self.rho, "damping": self.damping}


def sphere_cover(length: float, width: float, count: int) -> tuple[np.ndarray, float]:
    """Sphere centres along the link axis (offsets from the link centre [m]) and the covering
    radius: centres at -l/2 + (2i - 1) l / (2n), i = 1..n, radius sqrt((l / 2n)^2 + (w / 2)^2)
    (DESIGN.md 2b), the smallest radius at which n such spheres cover the rectangle."""
    i = np.arange(1, count + 1)
    offsets = -length / 2 + (2 * i - 1) * length / (2 * count)
    return offsets, float(np.hypot(length / (2 * count), width / 2))


class SphereShield(Shield):
    """The traditional shield: links covered by spheres (``Arm.spheres`` per link, covering
    radii), eq. (7) for every pair of spheres of a guarded link pair with r = r_a + r_b, and
    for every sphere of a link guarded against an obstacle, D = the exact distance from the
    sphere centre to the obstacle (a rectangle: ``point_rectangle_distance``; a circle of radius
    R_o at c_o: ``|c_s - c_o| - R_o``) and r = the sphere radius."""

    name = "spheres"
    family = "spheres"
    description = "Table I"

    def __init__(self, scene: Scene):
        super().__init__(scene)
        link_of, offsets, radii = [], [], []
        first_sphere = []
        link = 0
        for arm in scene.arms:
            for l, w, count in zip(arm.lengths, arm.widths, arm.spheres):
                off, rad = sphere_cover(l, w, count)
                first_sphere.append(len(link_of))
                link_of += [link] * count
                offsets += list(off)
                radii += [rad] * count
                link += 1
        first_sphere.append(len(link_of))
        self.sphere_link = np.asarray(link_of, dtype=np.intp)
        self.sphere_offset = np.asarray(offsets)
        self.sphere_radius = np.asarray(radii)
        n_links = scene.n_links
        ss_a, ss_b, so_s, so_o = [], [], [], []
        for a, b in self.body_pairs:
            sa = range(first_sphere[a], first_sphere[a + 1])
            if b < n_links:
                sb = range(first_sphere[b], first_sphere[b + 1])
                ss_a += [i for i in sa for _ in sb]
                ss_b += [k for _ in sa for k in sb]
            else:
                so_s += list(sa)
                so_o += [b - n_links] * len(sa)
        self._ssa, self._ssb = np.asarray(ss_a, dtype=np.intp), np.asarray(ss_b, dtype=np.intp)
        self._sos, self._soo = np.asarray(so_s, dtype=np.intp), np.asarray(so_o, dtype=np.intp)

    @property
    def n_pairs(self) -> int:
        return len(self._ssa) + len(self._sos)

    def pair_name(self, index: int) -> str:
        names = self.scene.body_names()

        def sphere(s):
            first = np.flatnonzero(self.sphere_link == self.sphere_link[s])[0]
            return f"{names[self.sphere_link[s]]}.sphere_{s - first}"

        if index < len(self._ssa):
            return f"{sphere(self._ssa[index])} / {sphere(self._ssb[index])}"
        k = index - len(self._ssa)
        return f"{sphere(self._sos[k])} / obstacle_{self._soo[k]}"

    @property
    def pair_bodies(self) -> np.ndarray:
        link = self.sphere_link
        sphere_pairs = np.column_stack((link[self._ssa], link[self._ssb]))
        obstacle_pairs = np.column_stack((link[self._sos], self.scene.n_links + self._soo))
        return np.concatenate((sphere_pairs, obstacle_pairs)).astype(np.intp)

    def kernel_data(self) -> dict:
        """``rho`` [m] and the sphere cover (module docstring): sphere_link (S,), sphere_offset
        (S,) [m], sphere_radius (S,) [m], sphere_pairs (P_ss, 2), sphere_obstacle_pairs (P_so, 2)."""
        return {"rho": self.rho, "sphere_link": self.sphere_link.copy(), "sphere_offset": self.sphere_offset.copy(),
                "sphere_radius": self.sphere_radius.copy(),
                "sphere_pairs": np.column_stack((self._ssa, self._ssb)).reshape(-1, 2),
                "sphere_obstacle_pairs": np.column_stack((self._sos, self._soo)).reshape(-1, 2)}

    def sphere_centers(self, kins: Sequence[Kinematics]) -> np.ndarray:
        """(..., n_spheres, 2) sphere centres [m]."""
        centers = np.concatenate([k.centers for k in kins], axis=-2)
        axes = np.concatenate([k.axes for k in kins], axis=-2)
        link = self.sphere_link
        return centers[..., link, :] + self.sphere_offset[:, None] * axes[..., link, :]

    def evaluate(self, kins: Sequence[Kinematics]) -> ShieldOutput:
        """Eq. (7) over the sphere terms at kins (per-arm ``Kinematics``, any leading batch
        axes), tau_avoid of eq. (6b), by the kernel (``kernel.shield_batch``; no term culled)."""
        return self._compiled(kins)


BUILTIN_SHIELDS = {"apf": APFShield, "spheres": SphereShield}  # one per compiled family, named for it
VARIANTS = {"apf_damped": DampedAPFShield}  # built-in shields of those families with terms of their own


def _missing(cls) -> list[str]:
    """What of the protocol class ``cls`` lacks, as phrases ("attribute family (a str)", ...)."""
    missing = [f"attribute {a} (a {t.__name__})" for a, t in REQUIRED_ATTRIBUTES.items()
               if not isinstance(getattr(cls, a, None), t)]
    missing += [f"method {m}()" for m in REQUIRED_METHODS if not callable(getattr(cls, m, None))]
    missing += [f"property {p}" for p in REQUIRED_PROPERTIES if not hasattr(cls, p)]
    try:
        inspect.signature(cls).bind(None)
    except TypeError:
        missing.append("__init__(scene)")
    except ValueError:  # no signature to inspect (a builtin): let a call decide
        pass
    return missing


def _check_family(what: str, cls: type) -> None:
    """A compiled family (``FAMILIES``), or ``FILTER`` with a ``filter`` method."""
    if cls.family == FILTER:
        if not callable(getattr(cls, "filter", None)):
            raise ValueError(f"{what} has family {FILTER!r} but lacks method filter(q, dq, u_ref)")
    elif cls.family not in FAMILIES:
        raise ValueError(f"{what} has family {cls.family!r}; the compiled kernel has {FAMILIES} (or {FILTER!r}: a "
                         f"torque filter)")


def _check_shield(name: str, cls: type) -> None:
    missing = _missing(cls)
    if missing:
        raise ValueError(f"shield {name!r} ({cls.__qualname__}) lacks {', '.join(missing)}; see the protocol "
                         f"in apf_envs.shield (subclass apf_envs.shield.APFShield or SphereShield)")
    _check_family(f"shield {name!r} ({cls.__qualname__})", cls)
    if cls.name != name:
        raise ValueError(f"shield {name!r} ({cls.__qualname__}) has name {cls.name!r}; a shield's name attribute "
                         f"must be the name it is registered under")


_SHIELDS = Registry("shield", "cls(scene)", _check_shield,
                    reserved={"none": "'none' means no shield; it cannot name a shield"})
SHIELDS = _SHIELDS.view  # read-only, live: name -> shield class


def register_shield(name: str, cls: type) -> type:
    """Register shield class ``cls`` as ``EnvConfig(shield=name)``; returns ``cls``. Refuses
    (``ValueError``) a name that is not an identifier, ``"none"``, a name already taken, a
    class lacking part of the protocol (attributes ``REQUIRED_ATTRIBUTES``, methods
    ``REQUIRED_METHODS``, properties ``n_pairs`` and ``pair_bodies``, ``__init__(scene)``),
    naming what is missing, a ``family`` the kernel does not have (``FAMILIES``) and a class
    whose ``name`` is not ``name``."""
    return _SHIELDS.register(name, cls)


def unregister_shield(name: str) -> None:
    """Remove a shield added with ``register_shield`` (the built-ins stay)."""
    _SHIELDS.unregister(name)


def shield_names() -> tuple[str, ...]:
    """The registered shield names, in registration order (the built-ins first)."""
    return _SHIELDS.names()


def _checked(shield):
    """``shield`` if it meets the protocol and its ``kernel_data()`` has its family's keys, a
    finite ``rho`` > 0 among them; else ``ValueError`` naming what is wrong."""
    cls = type(shield)
    missing = [m for m in _missing(cls) if m != "__init__(scene)"]
    if missing:
        raise ValueError(f"a shield object ({cls.__qualname__}) lacks {', '.join(missing)}; see apf_envs.shield")
    _check_family(f"shield {shield.name!r}", cls)
    data = shield.kernel_data()
    absent = [k for k in KERNEL_DATA[shield.family] if k not in data]
    if absent:
        raise ValueError(f"shield {shield.name!r}: kernel_data() lacks {absent} (family {shield.family!r} needs "
                         f"{KERNEL_DATA[shield.family]})")
    rho = data["rho"]
    if not (isinstance(rho, (int, float, np.floating)) and math.isfinite(rho) and rho > 0):
        raise ValueError(f"shield {shield.name!r}: kernel_data()['rho'] must be a finite number > 0 [m], got {rho!r}")
    return shield


def make_shield(scene: Scene, shield) -> Shield | None:
    """The shield object of registered name ``shield`` for ``scene`` (``SHIELDS``: ``"apf"`` ->
    APFShield, ``"spheres"`` -> SphereShield, ...); None/"none" -> None; a shield object
    (one meeting the protocol) passes through."""
    if shield is None or (isinstance(shield, str) and shield == "none"):
        return None
    if not isinstance(shield, str):
        if inspect.isclass(shield) or not hasattr(shield, "family"):
            raise ValueError(f"shield must be one of {shield_names()}, None, 'none' or a shield object, "
                             f"got {shield!r}")
        return _checked(shield)
    if shield not in _SHIELDS:
        raise ValueError(f"shield must be one of {shield_names()}, None or 'none' "
                         f"(apf_envs.shield.register_shield adds one), got {shield!r}")
    return _checked(_SHIELDS[shield](scene))


for _name, _cls in {**BUILTIN_SHIELDS, **VARIANTS}.items():
    _SHIELDS.register(_name, _cls, builtin=True)
