"""Moving bodies: people and parts that share the cell with the arms (issue 26).

A moving body is a disc (a person seen from above: radius 0.25 m) that translates with a declared
speed bound (1.6 m/s by default, the walking speed ISO/TS 15066 assumes for speed and separation
monitoring) and acceleration bound. It is an obstacle of the scene (``Obstacle.speed_bound`` > 0):
the shields see it, the audit checks every pair with it on exact geometry, the renderer draws it,
and the observation holds its position (the ``pose`` block) and its velocity (``body_velocity``).

Motion. Every control period k the body's driver chooses one velocity v_k, and the body moves on the
straight segment p_{k+1} = p_k + v_k ctrl_dt. Every driver keeps ``|v_k| <= speed_bound`` and
``|v_k - v_{k-1}| <= accel_bound ctrl_dt``, and brakes before the edge of its workspace so that it stays
inside (``BodyDriver.advance``). The drivers (``MovingBody.motion``):

- ``"path"``: through ``waypoints`` in order at ``speed`` (the bound by default), then back through
  them in reverse (a walkway), waiting ``dwell`` seconds at each end; the accel bound rounds the corners.
- ``"random_walk"``: towards waypoints drawn uniformly in the workspace from the env's generator
  (seeded by ``reset(seed=)``), a new one when the last is reached.
- ``"pursuit"``: towards the nearest point of any arm's link at full speed: a scripted adversary.

- ``"agent"``: the velocity an agent commands (PettingZoo: ``human_<k>``; its action in [-1, 1]^2
  is ``speed_bound * a / max(1, norm(a))``, the desired velocity, which the accel bound and the workspace
  then limit as for every driver: an action inside the space never raises).

A scripted body (path, random walk) with ``keep_clear`` (a distance [m]) yields as a person does: its
velocity towards each link's nearest surface point is capped so that it could still stop ``keep_clear``
from that link at its accel bound (the workspace edge's envelope v*, ``stop_speed``, on the exact
clearance); it goes on when the arm has moved, and a random walker blocked so draws a new waypoint.
Without it a scripted person walks through stopped arms (there is no contact model). Yielding is the
scene's behaviour, not a premise: the certificate covers every motion within the bounds either way.

What the shields can certify (``apf_envs.braking``, "Moving bodies"): the braking governor's
certificate charges every pair with a body its travel at the speed bound over the brake's time to
rest (plus the age of the body's pose, which is sampled once per control period), so no arm touches
a body while it moves, whatever the body does within its speed bound; a body can still walk into an
arm at rest (ISO/TS 15066's permitted case: ``passive_contact``). The APF shield's energy certificate
assumes static bodies and certifies nothing with a moving one: a body that moves injects energy into
the potential W at the rate ``dW/dp . v``, unbounded as a gap closes, so no bound on L = KE + W holds
(measured: the unlimited APF against a pursuer flung arms into the wall, ``docs/people.md``). So the
envs take moving bodies under the governor only, and refuse them otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .scene import Obstacle, Scene
from .shapes import names as shape_names

__all__ = ["ACCEL_BOUND", "KEEP_CLEAR", "MOTIONS", "MovingBody", "BodyDriver", "PRESETS", "SPEED_BOUND", "bodies_of",
           "default_workspace", "stop_speed", "with_bodies"]

SPEED_BOUND = 1.6  # [m/s] ISO/TS 15066's walking speed (ISO 13855's K = 1.6 m/s)
ACCEL_BOUND = 2.0  # [m/s^2] our default for a walking person (the certificate uses the speed bound only)
MOTIONS = ("path", "random_walk", "pursuit", "agent")
# a tolerance on the measured speed against the bound (rounding in p_{k+1} - p_k) [m/s]
SPEED_ROUNDING = 1e-9


def stop_speed(gap, ap: float, dt: float):
    """v*(e) = sqrt(a'^2 dt^2 + 2 a' e) - a' dt [m/s]: the fastest a body may go towards something e >= 0 away
    [m] (clipped at 0) and still stop short of it at deceleration a' [m/s^2] with one velocity per period
    dt: it moves at most e this period (v* dt + v*^2 / (2 a') = e) and can brake by a' dt per period after."""
    return np.sqrt((ap * dt) ** 2 + 2 * ap * np.maximum(gap, 0.0)) - ap * dt


def _number(owner: str, name: str, v, positive: bool = True) -> float:
    ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v)
    if not (ok and (v > 0 if positive else v >= 0)):
        raise ValueError(f"{owner}: {name} must be a finite number {'> 0' if positive else '>= 0'}, got {v!r}")
    return float(v)


def _point(owner: str, name: str, v) -> tuple[float, float]:
    arr = np.asarray(v, dtype=float) if np.ndim(v) == 1 else None
    if arr is None or arr.shape != (2,) or not np.isfinite(arr).all():
        raise ValueError(f"{owner}: {name} must be a finite point (x, y) [m], got {v!r}")
    return float(arr[0]), float(arr[1])


@dataclass(frozen=True)
class MovingBody:
    """One moving body (module docstring). ``start`` (x, y) [m]: where it is at every reset;
    ``radius`` [m]; ``speed_bound`` [m/s] and ``accel_bound`` [m/s^2], declared; ``motion``: one of
    ``MOTIONS``; ``waypoints``: the path's points after the start (``"path"``); ``speed``: the path's
    and the random walk's cruise speed (None: the bound); ``workspace``: ((x_min, y_min), (x_max,
    y_max)) the box its centre stays in (None: the scene's extent, ``default_workspace``); ``name``;
    ``keep_clear`` [m]: a path or random walk yields to the arms at this clearance (module docstring;
    None: it walks through them); ``dwell`` [s]: a path waits this long at each end (0: it turns at once)."""

    start: tuple[float, float]
    radius: float = 0.25
    speed_bound: float = SPEED_BOUND
    accel_bound: float = ACCEL_BOUND
    motion: str = "path"
    waypoints: tuple[tuple[float, float], ...] = ()
    speed: float | None = None
    workspace: tuple[tuple[float, float], tuple[float, float]] | None = None
    name: str = "human_0"
    keep_clear: float | None = None
    dwell: float = 0.0

    def __post_init__(self):
        if not (isinstance(self.name, str) and self.name):
            raise ValueError(f"MovingBody.name must be a non-empty string, got {self.name!r}")
        owner = f"moving body {self.name!r}"
        object.__setattr__(self, "start", _point(owner, "start", self.start))
        for name in ("radius", "speed_bound", "accel_bound"):
            object.__setattr__(self, name, _number(owner, name, getattr(self, name)))
        if self.motion not in MOTIONS:
            raise ValueError(f"{owner}: motion must be one of {MOTIONS}, got {self.motion!r}")
        points = tuple(_point(owner, f"waypoints[{k}]", p) for k, p in enumerate(self.waypoints))
        object.__setattr__(self, "waypoints", points)
        if self.motion == "path" and not points:
            raise ValueError(f"{owner}: motion='path' needs at least one waypoint after the start")
        if self.motion != "path" and points:
            raise ValueError(f"{owner}: waypoints apply to motion='path' only, got motion={self.motion!r}")
        if self.speed is not None:
            speed = _number(owner, "speed", self.speed)
            if speed > self.speed_bound:
                raise ValueError(f"{owner}: speed {speed:g} m/s exceeds its declared speed_bound "
                                 f"{self.speed_bound:g} m/s")
            object.__setattr__(self, "speed", speed)
        if self.workspace is not None:
            lo, hi = (_point(owner, f"workspace[{k}]", p) for k, p in enumerate(self.workspace))
            if not (lo[0] < hi[0] and lo[1] < hi[1]):
                raise ValueError(f"{owner}: workspace must be ((x_min, y_min), (x_max, y_max)) with min < max, "
                                 f"got {self.workspace!r}")
            object.__setattr__(self, "workspace", (lo, hi))
        object.__setattr__(self, "dwell", _number(owner, "dwell", self.dwell, positive=False))
        if self.dwell > 0 and self.motion != "path":
            raise ValueError(f"{owner}: dwell applies to motion='path' only, got motion={self.motion!r}")
        if self.keep_clear is not None:
            object.__setattr__(self, "keep_clear", _number(owner, "keep_clear", self.keep_clear, positive=False))
            if self.motion not in ("path", "random_walk"):
                raise ValueError(f"{owner}: keep_clear applies to motion='path' or 'random_walk' (a scripted person), "
                                 f"got motion={self.motion!r}")

    @property
    def cruise(self) -> float:
        """The path's and the random walk's speed [m/s]."""
        return self.speed_bound if self.speed is None else self.speed

    def obstacle(self) -> Obstacle:
        """The scene obstacle that stands for it at its start (a disc with its speed bound)."""
        return Obstacle.circle(self.start, self.radius, name=self.name, speed_bound=self.speed_bound)


# The presets (``EnvConfig.bodies`` by name): a person on a walkway across the paper scene, back and forth, and two
# people walking at random in the 8 x 6 cell (scene="arms8x6"), each starting above the arms' reach; every one of
# them yields to the arms 30 cm off (``keep_clear``): more than the governor charges a body's pose at rest (its
# speed bound times one period, 8 cm at 1.6 m/s and 50 ms), so arms stopped beside a waiting person may move off
# (at 5 cm both waited: the arms at rest, the person 6.6 cm from them, on most steps of an episode)
KEEP_CLEAR = 0.3
PRESETS = {
    "walkway": (MovingBody(start=(-4.4, 2.0), waypoints=((4.4, 2.0),), workspace=((-4.5, 0.3), (4.5, 3.5)),
                           keep_clear=KEEP_CLEAR, dwell=3.0),),
    "two_people": tuple(MovingBody(start=(x, 2.1), motion="random_walk", workspace=((-5.3, 0.3), (5.3, 2.3)),
                                   name=f"human_{k}", keep_clear=KEEP_CLEAR) for k, x in enumerate((-5.0, 5.0))),
}


def default_workspace(scene: Scene) -> tuple[tuple[float, float], tuple[float, float]]:
    """The box every arm can reach, grown by nothing: from the lowest base less its reach to the highest
    base plus its reach, in x and y [m] (a body outside it meets no arm)."""
    lo = np.min([np.asarray(a.base) - sum(a.lengths) for a in scene.arms], axis=0)
    hi = np.max([np.asarray(a.base) + sum(a.lengths) for a in scene.arms], axis=0)
    return (float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1]))


def bodies_of(value) -> tuple[MovingBody, ...]:
    """``EnvConfig.bodies`` as a tuple of ``MovingBody`` (each a ``MovingBody`` or a dict of its fields), or
    a preset's (``PRESETS``) by name."""
    if value is None:
        return ()
    if isinstance(value, str):
        if value not in PRESETS:
            raise ValueError(f"bodies must be a sequence of MovingBody (or dicts of its fields) or a preset name, one "
                             f"of {tuple(PRESETS)}; got {value!r}")
        return PRESETS[value]
    if isinstance(value, (MovingBody, dict)):
        value = (value,)
    if not isinstance(value, (tuple, list)):
        raise ValueError(f"bodies must be a sequence of MovingBody (or dicts of its fields), got {value!r}")
    out = []
    for k, b in enumerate(value):
        if isinstance(b, dict):
            try:
                b = MovingBody(**b)
            except TypeError as e:
                raise ValueError(f"bodies[{k}]: {e}; MovingBody's fields are start, radius, speed_bound, "
                                 "accel_bound, motion, waypoints, speed, workspace, name") from None
        if not isinstance(b, MovingBody):
            raise ValueError(f"bodies[{k}] must be a MovingBody or a dict of its fields, got {type(b).__name__}")
        out.append(b)
    names = [b.name for b in out]
    if len(set(names)) != len(names):
        raise ValueError(f"bodies must have distinct names, got {names}")
    return tuple(out)


def with_bodies(scene: Scene, bodies: tuple[MovingBody, ...]) -> Scene:
    """``scene`` with one disc obstacle per body at its start, after its own obstacles. Refuses a body
    whose start, waypoints or workspace leave the workspace, whose start overlaps a static obstacle, and
    a name a body of the scene already has."""
    import dataclasses

    from .safety import pair_distance

    if not bodies:
        return scene
    taken = set(scene.body_names())
    for b in bodies:
        owner = f"moving body {b.name!r}"
        if b.name in taken:
            raise ValueError(f"{owner}: the scene already has a body of that name")
        (x0, y0), (x1, y1) = b.workspace or default_workspace(scene)
        for what, (x, y) in [("start", b.start)] + [(f"waypoints[{k}]", p) for k, p in enumerate(b.waypoints)]:
            if not (x0 <= x <= x1 and y0 <= y <= y1):
                raise ValueError(f"{owner}: {what} {(x, y)} leaves its workspace x in [{x0:g}, {x1:g}], y in "
                                 f"[{y0:g}, {y1:g}] m")
        disc = b.obstacle()
        for k, o in enumerate(scene.obstacles):
            if o.is_circle:
                d = math.dist(disc.center, o.center) - disc.radius - o.radius
            else:  # (the rectangle or capsule first: pair_distance takes a circle as the second body)
                centers, angles = np.array([[o.center, disc.center]]), np.array([[o.angle, 0.0]])
                sizes = np.array([[o.length, o.width], [disc.length, disc.width]])
                codes = np.array([shape_names().index(o.shape), shape_names().index("circle")])
                d = float(pair_distance(centers, angles, sizes, [[0, 1]], shapes=codes)[0, 0])
            if d <= 0:
                name = scene.body_names()[scene.n_links + k]
                raise ValueError(f"{owner}: its start {b.start} overlaps obstacle {name!r} (distance {d:.3g} m); "
                                 "start it in free space")
    return dataclasses.replace(scene, obstacles=scene.obstacles + tuple(b.obstacle() for b in bodies))


class BodyDriver:
    """The bodies of N envs: positions ``p`` and the last period's velocities ``v``, (N, n_bodies, 2),
    and the drivers' state (the path's next waypoint and direction, the random walk's waypoint). One
    ``advance`` per control period (module docstring)."""

    def __init__(self, bodies: tuple[MovingBody, ...], scene: Scene, num_envs: int, ctrl_dt: float):
        self.bodies, self.dt, self.num_envs = bodies, float(ctrl_dt), num_envs
        M = len(bodies)
        self.start = np.array([b.start for b in bodies], dtype=float).reshape(M, 2)
        self.bound = np.array([b.speed_bound for b in bodies])
        self.accel = np.array([b.accel_bound for b in bodies])
        self.cruise = np.array([b.cruise for b in bodies])
        boxes = [b.workspace or default_workspace(scene) for b in bodies]
        self.lo = np.array([bx[0] for bx in boxes]).reshape(M, 2)
        self.hi = np.array([bx[1] for bx in boxes]).reshape(M, 2)
        self.agents = [k for k, b in enumerate(bodies) if b.motion == "agent"]
        self.yielding = [k for k, b in enumerate(bodies) if b.keep_clear is not None]
        self.p = np.broadcast_to(self.start, (num_envs, M, 2)).copy()
        self.v = np.zeros((num_envs, M, 2))
        self.target = self.p.copy()
        self.leg = np.zeros((num_envs, M), dtype=np.int64)  # a path: index into its ping-pong sequence
        self.wait = np.zeros((num_envs, M))  # a path: the dwell left at the end it reached [s]
        self._paths = [np.array((b.start,) + b.waypoints) for b in bodies]
        # a path's waypoint indices in the order walked: forth, then back to the start
        self._cycles = [list(range(1, len(p))) + list(range(len(p) - 2, -1, -1)) for p in self._paths]
        self.rngs = [None] * num_envs

    def reset(self, rngs, idx) -> None:
        """Envs ``idx`` back to the bodies' starts, at rest; each env's random walk draws from ``rngs[b]``."""
        idx = np.asarray(idx, dtype=np.int64)
        self.p[idx] = self.start
        self.v[idx] = 0.0
        self.leg[idx] = 0
        self.wait[idx] = 0.0
        for b in idx:
            self.rngs[b] = rngs[b]
            for k in range(len(self.bodies)):
                self.target[b, k] = self._next_target(int(b), k)

    def _next_target(self, b: int, k: int) -> np.ndarray:
        body = self.bodies[k]
        if body.motion == "path":
            cycle = self._cycles[k]
            self.leg[b, k] = (self.leg[b, k] + 1) % len(cycle)
            return self._paths[k][cycle[self.leg[b, k] - 1]]
        if body.motion == "random_walk":
            return self.rngs[b].uniform(self.lo[k], self.hi[k])
        return self.p[b, k].copy()

    def _at_end(self, b: int, k: int) -> bool:
        """Whether env b's path k has just reached one end of its ping-pong (its last waypoint or its start)."""
        return self._cycles[k][self.leg[b, k] - 1] in (0, len(self._paths[k]) - 1)

    def desired(self, nearest=None, actions=None, surfaces=None) -> np.ndarray:
        """(N, n_bodies, 2) each body's desired velocity this period before its accel bound and workspace:
        towards its target at its cruise speed, slowing to arrive (``"path"``, ``"random_walk"``); towards
        ``nearest`` (N, n_bodies, 2), the closest arm point, at its bound (``"pursuit"``); the agent's
        ``actions`` (N, n_agents, 2) in [-1, 1] (``"agent"``; zero without). A body k with ``keep_clear``
        yields (``_yield``) to the links ``surfaces[k]``: (directions (N, n_links, 2) from its centre towards
        each link's nearest surface point, distances (N, n_links) [m] from its centre to it)."""
        want = np.zeros_like(self.v)
        for k, body in enumerate(self.bodies):
            if body.motion in ("path", "random_walk"):
                reached = np.hypot(*np.moveaxis(self.target[:, k] - self.p[:, k], -1, 0)) < 1e-3
                waiting = self.wait[:, k] > 1e-9
                self.wait[:, k] = np.maximum(self.wait[:, k] - self.dt, 0.0)
                for b in np.flatnonzero(reached & ~waiting):  # a new target once this one is reached
                    end = body.dwell > 0 and self._at_end(int(b), k)
                    self.target[b, k] = self._next_target(int(b), k)
                    if end:
                        self.wait[b, k] = body.dwell
                goal = np.where((self.wait[:, k] > 1e-9)[:, None], self.p[:, k], self.target[:, k])
                speed = self.cruise[k]
            elif body.motion == "pursuit":
                goal, speed = (self.p[:, k] if nearest is None else nearest[:, k]), self.bound[k]
            else:
                j = self.agents.index(k)
                a = np.zeros((self.num_envs, 2)) if actions is None else np.asarray(actions, float)[:, j]
                norm = np.maximum(np.hypot(a[:, 0], a[:, 1]), 1.0)
                want[:, k] = self.bound[k] * a / norm[:, None]
                continue
            d = goal - self.p[:, k]
            dist = np.hypot(d[:, 0], d[:, 1])
            # arrive at rest: no faster than the per-axis accel bound a' stops in the distance left (``stop_speed``),
            # nor than reaches it this period
            s = np.minimum(np.minimum(speed, stop_speed(dist, self.accel[k] / math.sqrt(2.0), self.dt)),
                           dist / self.dt)
            with np.errstate(invalid="ignore", divide="ignore"):
                want[:, k] = np.where(dist[:, None] > 0, d / dist[:, None], 0.0) * s[:, None]
            if body.keep_clear is not None:
                want[:, k], blocked = self._yield(k, want[:, k], *surfaces[k])
                if body.motion == "random_walk":
                    for b in np.flatnonzero(blocked):  # a new waypoint: this one lies behind an arm
                        self.target[b, k] = self._next_target(int(b), k)
        return want

    def _yield(self, k, want, towards, distance):
        """Body k's desired velocities ``want`` (N, 2) with their part towards each link (``towards`` (N, n_links,
        2) unit vectors, ``distance`` (N, n_links) from its centre [m]) capped at v*(gap), gap its clearance less
        keep_clear (``stop_speed`` at a' = accel_bound / sqrt(2)): fast enough to stop at keep_clear
        at the accel bound, no faster; the links nearest first. Returns them and where the caps left the body
        less than 1 cm/s of its wish (N,) bool: blocked."""
        body = self.bodies[k]
        cap = stop_speed(distance - body.radius - body.keep_clear, self.accel[k] / math.sqrt(2.0), self.dt)
        out = want.copy()
        rows = np.arange(len(want))
        for j in np.argsort(distance, axis=1).T:  # the nearest link of every env first
            u = towards[rows, j]
            cut = np.maximum(np.sum(out * u, axis=1) - cap[rows, j], 0.0)
            out -= cut[:, None] * u
        wish = np.hypot(want[:, 0], want[:, 1])
        return out, np.hypot(out[:, 0], out[:, 1]) < wish - 0.01

    def advance(self, want, mask) -> np.ndarray:
        """Move the masked envs' bodies one period towards the desired velocities ``want`` (N, n_bodies, 2).
        Each axis of the velocity changes by at most a' dt, a' = accel_bound / sqrt(2) (so the vector changes
        by at most accel_bound dt), and towards an edge of the workspace at distance e it is at most
        v*(e) = sqrt(a'^2 dt^2 + 2 a' e) - a' dt, which moves it at most e this period (v* dt + v*^2 / (2 a') = e)
        and leaves room to brake by a' dt per period after (from v <= v*(e), v - a' dt <= v*(e - v dt)): so the
        two limits always intersect and the body never leaves. Then the speed is scaled to at most the bound
        (towards 0, which both limits hold, by at most the change it had). Returns the new positions (N,
        n_bodies, 2) (also ``p``); ``v`` holds the period's velocities."""
        dt = self.dt
        ap = (self.accel / math.sqrt(2.0))[None, :, None]
        low = np.maximum(self.v - ap * dt, -stop_speed(self.p - self.lo, ap, dt))
        high = np.minimum(self.v + ap * dt, stop_speed(self.hi - self.p, ap, dt))
        high = np.maximum(high, low)  # (low <= high: rounding)
        v = np.minimum(np.maximum(want, low), high)
        speed = np.hypot(v[..., 0], v[..., 1])
        v *= np.where(speed > self.bound, self.bound / np.maximum(speed, 1e-300), 1.0)[..., None]
        self.v = np.where(mask[:, None, None], v, self.v)
        self.p = np.where(mask[:, None, None], self.p + self.v * dt, self.p)
        return self.p

    def drive(self, velocities, mask) -> np.ndarray:
        """Move the masked envs' bodies one period at exactly ``velocities`` (N, n_bodies, 2) [m/s], for a
        caller that drives them itself; a velocity above a body's speed bound, or a change above its accel
        bound times ctrl_dt, is refused (nothing is clipped). Returns the new positions."""
        v = np.asarray(velocities, dtype=float)
        if v.shape != self.v.shape or not np.isfinite(v).all():
            raise ValueError(f"velocities must be finite, of shape {self.v.shape}, got shape {v.shape}")
        speed = np.hypot(v[..., 0], v[..., 1])
        change = np.hypot(*np.moveaxis(v - self.v, -1, 0))
        for what, value, bound in (("speed", speed, self.bound), ("acceleration", change / self.dt, self.accel)):
            over = mask[:, None] & (value > bound * (1 + 1e-12))
            if over.any():
                b, k = (int(i[0]) for i in np.nonzero(over))
                raise ValueError(f"moving body {self.bodies[k].name!r} (env {b}): {what} {value[b, k]:.6g} exceeds "
                                 f"its declared bound {bound[k]:g}; the certificate covers motion within the bounds")
        self.v = np.where(mask[:, None, None], v, self.v)
        self.p = np.where(mask[:, None, None], self.p + self.v * self.dt, self.p)
        return self.p
