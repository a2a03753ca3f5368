"""The torch-facing simulator: ``step`` and ``rollout``, differentiable in every tensor input."""

from __future__ import annotations

import copy
import dataclasses
import time
import warnings
from typing import Callable, Literal, Union

import torch
from torch.autograd.function import once_differentiable
from torch.utils.checkpoint import checkpoint

from clothgrad.collision.closest_per_side import select_closest_per_side
from clothgrad.collision.detect import ImpactDetector
from clothgrad.collision.intersection import edge_face_crossings
from clothgrad.errors import SimulationError
from clothgrad.forces.repulsion import ContactPairs
from clothgrad.response.impact_zones import CollisionFallbackWarning, ResponseSettings, resolve_impacts
from clothgrad.model import Model
from clothgrad.materials.lookup import stretching_grid
from clothgrad.scene.spec import Scene
from clothgrad.solver.implicit_euler import StepInputs, implicit_euler_step
from clothgrad.solver.linear import LinearSolver
from clothgrad.solver.patterns import GrowingPattern, PatternCache
from clothgrad.solver.project_outside import project_outside
from clothgrad.state import PARAM_SHAPES, Params, State
from clothgrad.validation import check_geometry, check_tensor

ForceSchedule = Union[torch.Tensor, Callable[[int, State], torch.Tensor], None]
TargetSchedule = Union[torch.Tensor, Callable[[int], torch.Tensor], None]
ObstacleSchedule = Union[torch.Tensor, Callable[[int], torch.Tensor], None]


class Simulator:
    """A differentiable cloth simulator for one scene.

    Builds the static data once (topology, rest shape, masses, block pattern, kernels); ``step``
    maps a ``State`` to the next, ``rollout`` runs many steps. Gradients flow to the initial
    state, every ``Params`` field, control forces, handle targets and obstacle positions, through
    the implicit solve and through the collision response (repulsion, friction and the impact-zone
    QPs with their contact geometry).

    Args:
        scene: The scene (``clothgrad.load_scene``).
        dtype: ``torch.float64`` (default; needed for gradient checks) or ``torch.float32``.
        device: Torch device of all tensors.
        max_speed: A vertex faster than this [m/s] counts as a blow-up.
        collision_backward: Backward mode of the impact-zone QPs: ``"qr"`` (the paper's method)
            or ``"kkt"`` (the dense baseline); they give the same gradient.
        contact_gradients: ``"full"`` (default) differentiates everything; ``"original"``
            reproduces the original code's cuts: impact times held constant, repulsion and
            friction constants of the backward pass.
        initial_intersections: What to do when the scene's initial state has edge–triangle
            crossings (impact zones cannot undo them): ``"error"`` (default) or ``"warn"``.
            The original work's crumpled 64 × 64 pyramid state has one self-intersection.
    """

    def __init__(
        self,
        scene: Scene,
        *,
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
        max_speed: float = 1e3,
        collision_backward: Literal["qr", "kkt"] = "qr",
        initial_intersections: Literal["error", "warn"] = "error",
        contact_gradients: Literal["full", "original"] = "full",
    ):
        if not isinstance(scene, Scene):
            raise TypeError(f"scene must be a clothgrad Scene (see clothgrad.load_scene), got {type(scene).__name__}")
        if dtype not in (torch.float32, torch.float64):
            raise TypeError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        if not (scene.dt > 0):
            raise ValueError(f"scene {scene.name}: time step must be positive, got dt={scene.dt}")
        if not (max_speed > 0):
            raise ValueError(f"max_speed must be positive, got {max_speed}")
        if initial_intersections not in ("error", "warn"):
            raise ValueError(f"initial_intersections must be 'error' or 'warn', got {initial_intersections!r}")
        if collision_backward not in ("qr", "kkt"):
            raise ValueError(f"collision_backward must be 'qr' or 'kkt', got {collision_backward!r}")
        if contact_gradients not in ("full", "original"):
            raise ValueError(f"contact_gradients must be 'full' or 'original', got {contact_gradients!r}")
        self._options = dict(
            dtype=dtype, device=device, max_speed=max_speed, collision_backward=collision_backward,
            initial_intersections=initial_intersections, contact_gradients=contact_gradients,
        )
        self.scene = scene
        self.dtype = dtype
        self.device = _checked_device(device)
        self.max_speed = float(max_speed)
        self.collision_backward = collision_backward
        self.contact_gradients = contact_gradients
        self.model = Model(scene, dtype=dtype, device=self.device)
        self._linear_solver = LinearSolver()
        self._patterns = PatternCache(self.model.pattern)
        self._contact_pattern = GrowingPattern(self._patterns)
        self.collisions_enabled = "collision" not in scene.disable
        self._detector = None
        if self.collisions_enabled:
            # the next step's proximity pairs come out of this step's impact search when the
            # response moves nothing (ImpactDetector)
            proximity = None if "proximity" in scene.disable else scene.magic.repulsion_thickness
            self._detector = ImpactDetector(self.model.primitives, proximity_thickness=proximity)
        self._response = ResponseSettings(
            thickness=scene.magic.projection_thickness,
            backward=collision_backward,
            time_gradient=contact_gradients == "full",
            independent_impacts=scene.independent_impacts,
            # one impact per vertex and pass needs more passes: the original allows 100
            max_iterations=100 if scene.independent_impacts else ResponseSettings.max_iterations,
        )
        self._stats: dict[int, dict] = {}
        self._fallback_warned = False
        self._last_close_pairs = 0
        self._check_geometry(f"scene {scene.name}: the initial positions", self.model.initial_x)
        if self._detector is not None:
            self._check_start_is_intersection_free(initial_intersections)

    # ------------------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict:
        # Warp objects (BVHs, kernel launches) hold ctypes pointers: pickle what the simulator
        # was built from and build it again on load
        return {"scene": self.scene, "options": self._options}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["scene"], **state["options"])

    def options(self) -> dict:
        """The keyword arguments this simulator was built with (``Simulator(scene, **options)``)."""
        return dict(self._options)

    # ----------------------------------------------------------------------------- properties
    @property
    def num_vertices(self) -> int:
        """Number of cloth vertices V."""
        return self.model.vertex_count

    @property
    def faces(self) -> torch.Tensor:
        """Cloth faces, int64 [F, 3]."""
        return self.model.face_indices

    @property
    def dt(self) -> float:
        """Time step [s]."""
        return self.scene.dt

    @property
    def handle_nodes(self) -> torch.Tensor:
        """Vertices held by handles, int64 [N] (the rows of ``handle_targets``)."""
        return self.model.handle_nodes

    @property
    def obstacle_faces(self) -> torch.Tensor:
        """All obstacles' faces, concatenated, int64 [Fo, 3] (rows of ``obstacle_vertices``)."""
        return self.model.obstacle_faces

    @property
    def num_obstacle_vertices(self) -> int:
        """Number of obstacle vertices Vo (all obstacles)."""
        return self.model.obstacle_vertex_count

    def obstacle_vertices(self, step: int) -> torch.Tensor:
        """Obstacle vertex positions [m], [Vo, 3], at time ``step · dt`` (scripted motion)."""
        return self.model.obstacle_vertices(step * self.dt)

    def obstacle_trajectory(self, num_steps: int) -> torch.Tensor:
        """Scripted obstacle positions at steps ``0 … num_steps`` [m], [num_steps + 1, Vo, 3]
        (a starting point for an ``obstacle_vertices`` input to optimize)."""
        if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 0:
            raise ValueError(f"num_steps must be a non-negative int, got {num_steps!r}")
        return torch.stack([self.obstacle_vertices(k) for k in range(num_steps + 1)])

    @property
    def params(self) -> Params:
        """A fresh copy of the scene's parameters (same as ``default_params()``)."""
        return self.default_params()

    def default_params(self) -> Params:
        """The scene's parameters as new tensors (safe to modify or ``requires_grad_``)."""
        m, s = self.model.material, self.scene
        values = {
            "density": m.density,
            "stretching": m.stretching,
            "bending": m.bending,
            "wind_velocity": s.wind.velocity,
            "gravity": s.gravity,
            "wind_density": s.wind.density,
            "wind_drag": s.wind.drag,
            "damping": m.damping,
        }
        return Params(**{k: torch.tensor(v, dtype=self.dtype, device=self.device) for k, v in values.items()})

    def initial_state(self) -> State:
        """The scene's initial state (new tensors): positions [m] and velocities [m/s], [V, 3]."""
        return State(x=self.model.initial_x.clone(), v=self.model.initial_v.clone(), step=0)

    def handle_targets(self, step: int) -> torch.Tensor:
        """Scripted handle targets [m], [N, 3], for the step starting at ``step · dt``."""
        return self.model.handle_targets((step + 1) * self.dt)

    # ---------------------------------------------------------------------------- simulation
    def step(
        self,
        state: State,
        *,
        params: Params | None = None,
        forces: torch.Tensor | None = None,
        handle_targets: torch.Tensor | None = None,
        obstacle_vertices: torch.Tensor | None = None,
    ) -> State:
        """Advance one time step.

        Args:
            state: Current state; ``state.step`` selects the handle schedule.
            params: Parameters (default: the scene's).
            forces: External control force per vertex [N], [V, 3].
            handle_targets: Handle target positions [m], [N, 3] (default: scripted, evaluated
                at the end of the step).
            obstacle_vertices: Obstacle positions at the start and at the end of the step [m],
                [2, Vo, 3] (default: scripted). Obstacles move linearly within the step.

        Returns:
            The next state.

        Raises:
            SimulationError: Non-finite or runaway result (with the step number);
                ``CollisionResolutionError`` (a ``SimulationError``) when the collision response
                cannot make the step intersection-free.
        """
        _check_autograd_mode(state, params, forces, handle_targets, obstacle_vertices)
        params = self._checked_params(params)
        self._check_state(state)
        if obstacle_vertices is not None:
            self._check_obstacles(obstacle_vertices, 1)
        return self._step(state, params, forces, handle_targets, obstacle_vertices)

    def rollout(
        self,
        num_steps: int,
        *,
        state: State | None = None,
        params: Params | None = None,
        forces: ForceSchedule = None,
        handle_targets: TargetSchedule = None,
        obstacle_vertices: ObstacleSchedule = None,
        checkpoint_every: int | None = None,
    ) -> torch.Tensor:
        """Run ``num_steps`` steps and return every position.

        Args:
            num_steps: Number of steps T (>= 0).
            state: Start state (default: ``initial_state()``).
            params: Parameters (default: the scene's).
            forces: Control forces [N]: a tensor [T, V, 3], or a callable
                ``(step, state) -> [V, 3]`` (e.g. a policy), or ``None``.
            handle_targets: Handle targets [m]: a tensor [T, N, 3], a callable
                ``step -> [N, 3]``, or ``None`` for the scripted motion.
            obstacle_vertices: Obstacle positions [m] at steps ``0 … T``: a tensor
                [T + 1, Vo, 3], a callable ``step -> [Vo, 3]``, or ``None`` for the scripted
                motion (``obstacle_trajectory``). Differentiable.
            checkpoint_every: Store only every K-th state for backward and recompute the
                steps between (memory grows with T / K + K instead of T).

        Returns:
            Positions [m], [T + 1, V, 3] (index 0 is the start state).
        """
        _check_autograd_mode(state, params, forces, handle_targets, obstacle_vertices)
        if not isinstance(num_steps, int) or num_steps < 0:
            raise ValueError(f"num_steps must be a non-negative int, got {num_steps!r}")
        if checkpoint_every is not None and (
            isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, int) or checkpoint_every < 1
        ):
            raise ValueError(f"checkpoint_every must be a positive int (steps per segment) or None, got {checkpoint_every!r}")
        params = self._checked_params(params)
        state = self.initial_state() if state is None else state
        self._check_state(state)
        if isinstance(forces, torch.Tensor):
            check_tensor("forces", forces, (num_steps, self.num_vertices, 3), dtype=self.dtype, device=self.device)
        if isinstance(handle_targets, torch.Tensor):
            shape = (num_steps, self.model.handle_count, 3)
            check_tensor("handle_targets", handle_targets, shape, dtype=self.dtype, device=self.device)
        if isinstance(obstacle_vertices, torch.Tensor):
            self._check_obstacles(obstacle_vertices, num_steps)
        elif obstacle_vertices is not None and not callable(obstacle_vertices):
            raise TypeError(
                "obstacle_vertices must be a torch.Tensor [T + 1, Vo, 3], a callable step -> [Vo, 3] or None, "
                f"got {type(obstacle_vertices).__name__}"
            )

        self._stats = {}
        self._fallback_warned = False
        # every rollout grows its contact pattern from the static one: a rollout's bits do not
        # depend on the contacts of earlier ones (a pattern with their blocks factorizes with
        # other rounding, 1e-11 m apart after 100 wind steps, enough to decide a blow-up); the
        # patterns it meets again come from the cache, analysed
        self._contact_pattern = GrowingPattern(self._patterns)
        positions = [state.x]
        segment = checkpoint_every or num_steps
        done = 0
        while done < num_steps:
            count = min(segment, num_steps - done)
            run = _Segment(
                self, done, count, forces, handle_targets, obstacle_vertices, state.step,
                recomputed=checkpoint_every is not None,
            )
            inputs = run.inputs(state.x, state.v, state.geometry_x, params)
            if checkpoint_every is None:
                xs, v, geometry_x = run(*inputs)
            elif run.explicit:
                xs, v, geometry_x = _CheckpointedSegment.apply(run, *inputs)
            else:
                # a callable schedule may use tensors that are no input (a policy's weights):
                # torch's non-reentrant checkpointing finds them, at the price of keeping the
                # segment's graph nodes (not their saved tensors) until backward
                xs, v, geometry_x = checkpoint(run, *inputs, use_reentrant=False)
            positions.extend(xs.unbind(0))
            state = State(x=xs[-1], v=v, step=state.step + count, geometry_x=geometry_x)
            done += count
        return torch.stack(positions)

    # ------------------------------------------------------------------------------ internals
    def _step(
        self, state: State, params: Params, forces: torch.Tensor | None, handle_targets: torch.Tensor | None,
        obstacle_vertices: torch.Tensor | None = None, *, recomputed: bool = False,
        stretching_grid: torch.Tensor | None = None,
    ) -> State:
        # a step that checkpointing recomputes in backward must repeat its forward exactly: its
        # contact pattern is then its own (static + its blocks), not the one kept between steps;
        # stretching_grid: the tabulated lookup of params.stretching, when a rollout has it
        n = state.step
        if forces is not None:
            check_tensor("forces", forces, (self.num_vertices, 3), dtype=self.dtype, device=self.device)
        if handle_targets is None:
            handle_targets = self.handle_targets(n)
        else:
            shape = (self.model.handle_count, 3)
            check_tensor("handle_targets", handle_targets, shape, dtype=self.dtype, device=self.device)
        if obstacle_vertices is None:
            obstacle_start, obstacle_end = self.obstacle_vertices(n), self.obstacle_vertices(n + 1)
        else:
            obstacle_start, obstacle_end = obstacle_vertices.unbind(0)
        obstacle_velocity = (obstacle_end - obstacle_start) / self.dt
        geometry_x = None
        if self.scene.cached_geometry:
            geometry_x = state.x if state.geometry_x is None else state.geometry_x
        contacts = self._close_pairs(state.x, obstacle_start, geometry_x)
        inputs = StepInputs(
            dt=self.dt,
            forces=forces,
            handle_targets=handle_targets,
            # the original evaluates handles at the end of the step, as their targets
            handle_weights=self.model.handle_weights((n + 1) * self.dt),
            contacts=contacts,
            obstacle_positions=obstacle_start,
            obstacle_velocities=obstacle_velocity,
            contact_gradients=self.contact_gradients == "full",
            geometry_x=geometry_x,
            linear_solver=self._linear_solver,
            contact_pattern=GrowingPattern(self._patterns) if recomputed else self._contact_pattern,
            stretching_grid=stretching_grid,
        )
        clock = time.perf_counter()
        try:
            x, v = implicit_euler_step(self.model, state.x, state.v, params, inputs)
        except FloatingPointError as error:
            raise SimulationError(n, str(error)) from error
        start = state.x
        if self.scene.project_outside and contacts is not None and contacts.count:
            mass = params.density * self.model.vertex_area
            inverse_mass = torch.cat([1.0 / mass, mass.new_zeros(self.num_obstacle_vertices)])
            shift = project_outside(
                torch.cat([state.x, obstacle_start]), contacts, inverse_mass,
                self.scene.magic.projection_thickness, self.num_vertices,
            )
            start, x = state.x + shift, x + shift
        record = {"physics_seconds": time.perf_counter() - clock, **self._linear_solver.step_record()}
        self._check_blow_up(n, x, v)
        # the original refreshes its cached geometry after the solve, and again after a
        # collision response that found impacts
        geometry_next = start
        if self._detector is not None:
            x, v, moved = self._respond(state, start, x, v, params, obstacle_start, obstacle_end, record)
            if moved:
                geometry_next = x
        # keyed by step: a checkpointed segment recomputed in backward overwrites its records
        self._stats[n] = record
        geometry_next = geometry_next if self.scene.cached_geometry else None
        if torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in (x, v, geometry_next)):
            x, v = _FirstOrderOnly.apply(x, v)
            if geometry_next is not None:
                (geometry_next,) = _FirstOrderOnly.apply(geometry_next)
        return State(x=x, v=v, step=n + 1, geometry_x=geometry_next)

    def _check_start_is_intersection_free(self, action: str) -> None:
        """Impact zones keep a state intersection-free only if it starts so."""
        positions = torch.cat([self.model.initial_x, self.obstacle_vertices(0)])
        crossings = edge_face_crossings(self._detector.broad_phase, positions)
        if crossings.shape[0]:
            message = (
                f"scene {self.scene.name}: the initial state is not intersection-free: "
                f"{crossings.shape[0]} edge–triangle crossings (combined cloth + obstacle numbering; "
                f"first (edge, face) pairs: {crossings[:5].tolist()}); move the cloth or the obstacles "
                "apart, or pass initial_intersections='warn' to simulate anyway"
            )
            if action == "error":
                raise ValueError(message)
            warnings.warn(message, stacklevel=3)

    def _close_pairs(
        self, x: torch.Tensor, obstacle_start: torch.Tensor, geometry_x: torch.Tensor | None
    ) -> ContactPairs | None:
        """Pairs within the repulsion thickness at the start of the step (``None`` when the
        scene disables proximity or collisions); in the ``diffsim`` dialect only the closest
        pair per primitive and side, with its geometry (``closest_per_side``)."""
        if self._detector is None or "proximity" in self.scene.disable:
            return None
        m = self.model
        positions = torch.cat([x, obstacle_start])
        vertices, edge_edge, pair = self._detector.close_pairs(positions.detach(), self.scene.magic.repulsion_thickness)
        if pair.shape[0] == 0:  # nothing close: no selection, no areas to look up
            self._last_close_pairs = 0
            return ContactPairs(vertices=vertices, edge_edge=edge_edge, stiffness=positions.new_zeros(0))
        weights = normal = None
        primitive_area = m.primitive_vertex_area, m.primitive_face_area, m.primitive_edge_area
        if self.scene.proximity_selection == "closest_per_side":
            cached = torch.cat([x if geometry_x is None else geometry_x, obstacle_start])
            selected = select_closest_per_side(positions, cached, vertices, edge_edge, pair, m.proximity_adjacency)
            vertices, edge_edge, pair = vertices[selected.rows], edge_edge[selected.rows], pair[selected.rows]
            weights, normal = selected.weights, selected.normal
            primitive_area = m.contact_areas(obstacle_start.detach())
        vertex_area, face_area, edge_area = primitive_area
        vf, ee = pair[~edge_edge], pair[edge_edge]
        area = positions.new_zeros(pair.shape[0])
        area[~edge_edge] = torch.minimum(vertex_area[vf[:, 0]], face_area[vf[:, 1]])
        area[edge_edge] = torch.minimum(edge_area[ee[:, 0]], edge_area[ee[:, 1]])
        self._last_close_pairs = int(pair.shape[0])
        return ContactPairs(
            vertices=vertices, edge_edge=edge_edge, stiffness=self.scene.magic.collision_stiffness * area,
            weights=weights, normal=normal,
        )

    def _respond(
        self, state: State, start: torch.Tensor, x_tilde: torch.Tensor, v: torch.Tensor, params: Params,
        obstacle_start: torch.Tensor, obstacle_end: torch.Tensor, record: dict,
    ) -> tuple[torch.Tensor, torch.Tensor, bool]:
        """Impact zones: candidate positions → collision-free positions; velocities from the
        start positions ``start`` (after any projection) where an impact was found.

        Returns:
            ``(x, v, moved)``: ``moved`` when impacts were resolved.
        """
        mass = params.density * self.model.vertex_area
        x, stats = resolve_impacts(
            self._detector, state.x, x_tilde, obstacle_start, obstacle_end, mass, self._response, step=state.step,
        )
        record.update(
            impacts=stats.impacts, zones=stats.zones, zone_iterations=stats.zone_iterations,
            qp_sizes=stats.qp_sizes, qp_solvers=stats.qp_solvers, rigid_zones=stats.rigid_zones,
            fallbacks=stats.fallbacks, proximity_pairs=self._last_close_pairs,
            detection_seconds=stats.detection_seconds, qp_seconds=stats.qp_seconds,
        )
        if stats.fallbacks and not self._fallback_warned:
            self._fallback_warned = True
            warnings.warn(
                f"step {state.step}: the collision response used a fallback ({'; '.join(stats.fallbacks)}); "
                "such zones do not move as the QP would move them (sim.stats()['fallbacks'] lists every use; "
                "this warning is given once per rollout)",
                CollisionFallbackWarning,
                stacklevel=4,
            )
        if stats.impacts == 0:
            return x_tilde, v, False
        return x, (x - start) / self.dt, True

    def stats(self) -> dict[str, list]:
        """Per-step collision statistics of the steps since the last ``rollout`` began, one entry
        per step index in increasing order (a step index simulated twice, e.g. by recomputation
        under checkpointing or by ``step`` from the same state, keeps its last record).

        Returns:
            Lists with one entry per step: ``impacts`` (impacts resolved), ``zones``,
            ``zone_iterations``, ``qp_sizes`` ((n, m) of each zone QP solved; a zone whose impacts
            did not change since the previous pass keeps its solution), ``qp_solvers`` (``"dense"``
            or ``"sparse"`` for each of them: zones with more than ``DENSE_QP_ENTRIES`` entries in
            ``G`` are solved by the sparse interior-point method), ``rigid_zones`` (distinct cloth
            vertices moved rigidly, for zones whose constraints are infeasible, or frozen at their
            start positions, for zones that did not settle), ``fallbacks`` (each use of those
            fallbacks in words; a ``CollisionFallbackWarning`` is given at the first use in a
            rollout), ``proximity_pairs`` (pairs within the repulsion thickness at the start of
            the step), ``linear_solver`` (how the implicit matrix was
            factorized: ``"cholesky"``, CHOLMOD's supernodal Cholesky, or ``"lu (<reason>)"``,
            SuperLU where the matrix is not symmetric positive definite), and wall times [s]:
            ``physics_seconds`` (implicit step: assembly, factorization and solve),
            ``analysis_seconds`` (symbolic analysis of a new block pattern, 0 when reused),
            ``factorization_seconds`` (numeric factorization), ``solve_seconds`` (triangular
            solves), ``detection_seconds`` (broad + narrow phase), ``qp_seconds`` (zone QPs).
        """
        steps = sorted(self._stats)
        return {key: [copy.copy(self._stats[n].get(key, _NO_COLLISIONS.get(key))) for n in steps] for key in _STAT_KEYS}

    def _check_blow_up(self, step: int, x: torch.Tensor, v: torch.Tensor) -> None:
        if not bool(torch.isfinite(x).all() and torch.isfinite(v).all()):
            raise SimulationError(step, "non-finite positions or velocities")
        speed = float(v.detach().norm(dim=1).max()) if v.shape[0] else 0.0
        if speed > self.max_speed:
            raise SimulationError(step, f"runaway velocity {speed:.3g} m/s > max_speed {self.max_speed:.3g} m/s")

    def _check_obstacles(self, positions: torch.Tensor, num_steps: int) -> None:
        shape = (num_steps + 1, self.num_obstacle_vertices, 3)
        check_tensor("obstacle_vertices", positions, shape, dtype=self.dtype, device=self.device)

    def _check_state(self, state: State) -> None:
        if not isinstance(state, State):
            raise TypeError(f"state must be a clothgrad State, got {type(state).__name__}")
        shape = (self.num_vertices, 3)
        check_tensor("state.x", state.x, shape, dtype=self.dtype, device=self.device)
        check_tensor("state.v", state.v, shape, dtype=self.dtype, device=self.device)
        self._check_geometry("state.x", state.x)

    def _check_geometry(self, name: str, positions: torch.Tensor) -> None:
        """Degenerate faces, a collapsed cloth and (with collisions) coincident vertices are
        rejected before a step runs (the contact solvers have no answer for them)."""
        m = self.model
        check_geometry(name, positions, m.face_indices, m.face_area, coincident_vertices=self._detector is not None)

    def _checked_params(self, params: Params | None) -> Params:
        if params is None:
            return self.default_params()
        if not isinstance(params, Params):
            raise TypeError(f"params must be clothgrad Params, got {type(params).__name__}")
        for field in dataclasses.fields(params):
            value = getattr(params, field.name)
            check_tensor(f"params.{field.name}", value, PARAM_SHAPES[field.name], dtype=self.dtype, device=self.device)
        if not bool(params.density > 0):
            raise ValueError(f"params.density must be positive, got {float(params.density)} kg/m^2")
        if bool((params.stretching[:, [0, 2]] < 0).any()):
            raise ValueError("params.stretching: the stretch moduli k0 and k2 (columns 0 and 2) must be >= 0")
        if bool((params.bending < 0).any()):
            raise ValueError("params.bending: bending stiffness entries must be >= 0")
        for name in ("wind_density", "wind_drag", "damping"):
            if bool(getattr(params, name) < 0):
                raise ValueError(f"params.{name} must be >= 0, got {float(getattr(params, name))}")
        return params


def _checked_device(device: str | torch.device) -> torch.device:
    """The simulator's device: the CPU, or a CUDA device both torch and Warp can use (the Warp
    kernels run on it; docs/api.md says what runs where)."""
    device = torch.device(device)
    if device.type == "cpu":
        return device
    if device.type != "cuda":
        raise ValueError(f"device must be 'cpu' or a CUDA device ('cuda', 'cuda:1', ...), got {str(device)!r}")
    if not torch.cuda.is_available():
        raise ValueError(
            f"device {str(device)!r}: torch sees no CUDA device (torch {torch.__version__}, "
            f"CUDA build: {torch.version.cuda or 'no'}); install a CUDA build of torch or use device='cpu'"
        )
    import warp as wp

    if not wp.is_cuda_available():
        raise ValueError(f"device {str(device)!r}: Warp finds no CUDA driver or device; use device='cpu'")
    if device.index is None:
        device = torch.device("cuda", torch.cuda.current_device())
    return device


_UNSUPPORTED_TRANSFORM = (
    "clothgrad: {what} is not supported: the simulator's custom autograd Functions (Warp kernels, the "
    "sparse solve and its adjoint, the zone QPs) give first-order reverse-mode gradients only. Use "
    "loss.backward() or torch.autograd.grad (create_graph=False); for a batch, loop over its members"
)


def _check_autograd_mode(*inputs: object) -> None:
    """torch.func transforms (grad, vmap, jacrev, jvp, ...) and forward-mode dual tensors would
    fail inside a custom Function with a torch-internal message: refuse them here, clearly.

    Args:
        inputs: The user's inputs (states, params, tensors; anything else is skipped).
    """
    if torch._C._functorch.peek_interpreter_stack() is not None:
        raise NotImplementedError(_UNSUPPORTED_TRANSFORM.format(what="a torch.func transform (grad, vmap, jacrev, jvp, ...)"))
    tensors = []
    for value in inputs:
        if isinstance(value, State):
            tensors += [value.x, value.v]
        elif isinstance(value, Params):
            tensors += list(value.tensors())
        elif isinstance(value, torch.Tensor):
            tensors.append(value)
    if any(torch.autograd.forward_ad.unpack_dual(t).tangent is not None for t in tensors):
        raise NotImplementedError(_UNSUPPORTED_TRANSFORM.format(what="forward-mode AD (dual tensors)"))


class _FirstOrderOnly(torch.autograd.Function):
    """The identity on a step's output tensors, whose backward refuses double backward.

    Its gradient is the identity; it runs before the backward of anything inside the step, and
    grad mode is on in a backward only under ``create_graph=True``, whose second derivatives
    the simulator's Functions do not provide.
    """

    @staticmethod
    def forward(ctx, *tensors):  # type: ignore[override]
        return tuple(t.view_as(t) for t in tensors)

    @staticmethod
    def backward(ctx, *grads):  # type: ignore[override]
        if torch.is_grad_enabled():
            raise NotImplementedError(_UNSUPPORTED_TRANSFORM.format(what="double backward (create_graph=True)"))
        return grads


_STAT_KEYS = ("impacts", "zones", "zone_iterations", "qp_sizes", "qp_solvers", "rigid_zones", "fallbacks", "proximity_pairs",
              "linear_solver", "physics_seconds", "analysis_seconds", "factorization_seconds", "solve_seconds",
              "detection_seconds", "qp_seconds")
# what a step records for the collision keys when the scene has collisions disabled
_NO_COLLISIONS = {"impacts": 0, "zones": 0, "zone_iterations": 0, "qp_sizes": [], "qp_solvers": [], "rigid_zones": 0,
                  "fallbacks": [], "proximity_pairs": 0, "detection_seconds": 0.0, "qp_seconds": 0.0}


class _Segment:
    """A run of consecutive steps as a function of tensors (what checkpointing recomputes).

    ``offset`` indexes the rollout's schedules (forces, targets, obstacles); ``start`` is the
    absolute step count of the segment's first state; ``recomputed``: checkpointing runs it again
    in backward. Tensor schedules enter as this segment's slices, explicit inputs
    (``inputs``), so that checkpointing differentiates them; callables are called.
    """

    def __init__(
        self, sim: Simulator, offset: int, count: int, forces: ForceSchedule, targets: TargetSchedule,
        obstacles: ObstacleSchedule, start: int, *, recomputed: bool,
    ):
        self.sim, self.offset, self.count, self.start = sim, offset, count, start
        self.schedules = (forces, targets, obstacles)
        self.recomputed = recomputed
        # obstacles: positions at the segment's steps and at its end
        self._slices = tuple(
            schedule[offset : offset + count + extra]
            for schedule, extra in zip(self.schedules, (0, 0, 1))
            if isinstance(schedule, torch.Tensor)
        )

    @property
    def explicit(self) -> bool:
        """Whether every tensor the segment depends on is one of its ``inputs`` (no callable)."""
        return not any(callable(schedule) for schedule in self.schedules)

    def inputs(
        self, x: torch.Tensor, v: torch.Tensor, geometry_x: torch.Tensor | None, params: Params
    ) -> tuple[torch.Tensor | None, ...]:
        """The segment's inputs: start state (``geometry_x`` may be ``None``), parameters,
        slices of tensor schedules."""
        return (x, v, geometry_x, *params.tensors(), *self._slices)

    def __call__(self, x: torch.Tensor, v: torch.Tensor, geometry_x: torch.Tensor | None, *tensors: torch.Tensor):
        count = len(dataclasses.fields(Params))
        params = Params.from_tensors(tensors[:count])
        slices = iter(tensors[count:])
        forces, targets, obstacles = (next(slices) if isinstance(s, torch.Tensor) else s for s in self.schedules)
        state = State(x=x, v=v, step=self.start, geometry_x=geometry_x)
        # the tabulated stretching lookup depends on the parameters only: once per segment
        grid = stretching_grid(params.stretching) if self.sim.scene.stretching_lookup == "tabulated" else None
        xs = []
        for k in range(self.offset, self.offset + self.count):
            local = k - self.offset
            if callable(forces):
                f = forces(k, state)
            else:
                f = None if forces is None else forces[local]
            if callable(targets):
                t = targets(k)
            else:
                t = None if targets is None else targets[local]
            if callable(obstacles):
                o = torch.stack([obstacles(k), obstacles(k + 1)])
                self.sim._check_obstacles(o, 1)
            else:
                o = None if obstacles is None else obstacles[local : local + 2]
            state = self.sim._step(state, params, f, t, o, recomputed=self.recomputed, stretching_grid=grid)
            xs.append(state.x)
        return torch.stack(xs), state.v, state.geometry_x


class _CheckpointedSegment(torch.autograd.Function):
    """A segment run without recording; its backward runs it again with recording and
    differentiates that (checkpointing that keeps nothing but the segment's inputs).

    ``_CheckpointedSegment.apply(segment, *segment.inputs(...))`` for an ``explicit`` segment.
    """

    @staticmethod
    def forward(ctx, segment, *inputs):  # type: ignore[override]
        ctx.segment = segment
        ctx.save_for_backward(*inputs)
        return segment(*inputs)

    # The segment is a function y = S(u) of its inputs u; backward recomputes it with recording
    # (the same forward: steps with contacts use patterns of their own, see Simulator._step)
    # and returns ∂L/∂u = (∂S/∂u)ᵀ ∂L/∂y by reverse-mode through the recorded steps.
    @staticmethod
    @once_differentiable
    def backward(ctx, *grad_outputs):  # type: ignore[override]
        inputs = [None if t is None else t.detach().requires_grad_(t.requires_grad) for t in ctx.saved_tensors]
        with torch.enable_grad():
            outputs = ctx.segment(*inputs)
        wanted = [i for i, t in enumerate(inputs) if t is not None and t.requires_grad]
        pairs = [
            (y, g if g is not None else torch.zeros_like(y))
            for y, g in zip(outputs, grad_outputs)
            if isinstance(y, torch.Tensor) and y.requires_grad
        ]
        grads = [None] * len(inputs)
        if wanted and pairs:
            recorded, seeds = zip(*pairs)
            found = torch.autograd.grad(recorded, [inputs[i] for i in wanted], seeds, allow_unused=True)
            for i, grad in zip(wanted, found):
                grads[i] = grad
        return (None, *grads)
