"""Behaviour of the cell-to-cell PVO (velocity obstacles and PVOs) on hand-made grids."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch

from services.pvo_planner import pvo as pvo_module
from services.pvo_planner.pvo import (
    CollisionTerms,
    PvoKernel,
    collision_probability,
    collision_terms,
    inflated_radius_cells,
    kernel_for,
    prepare_plan,
    search_stencil,
)
from shared.geometry import GridGeometry
from shared.grid import LABEL_FREE, LABEL_UNKNOWN


class Scene:
    """An empty, fully seen grid to place cells on (offsets from the robot's cell)."""

    def __init__(self, *, size: tuple[int, int] = (31, 31), max_v: int = 2) -> None:
        self.geometry = GridGeometry(
            size_cells=size, cell_size_m=0.1, step_s=0.1, max_velocity_cells_per_step=max_v
        )
        n = self.geometry.num_velocity_bins
        self.occupancy = torch.zeros(size, dtype=torch.float32)
        self.velocity_pdf = torch.full((n, *size), 1.0 / n, dtype=torch.float32)
        self.labels = torch.full(size, LABEL_FREE, dtype=torch.int64)
        self.num_objects = 0

    def put(
        self,
        offset: tuple[int, int],
        *,
        occupancy: float,
        label: int,
        velocities: dict[tuple[int, int], float] | None = None,
    ) -> None:
        """Set one cell; ``velocities`` maps (vx, vy) to probability (default: static)."""
        cx, cy = self.geometry.center_index
        ix, iy = cx + offset[0], cy + offset[1]
        self.occupancy[ix, iy] = occupancy
        self.labels[ix, iy] = label
        self.velocity_pdf[:, ix, iy] = 0.0
        for (vx, vy), p in (velocities or {(0, 0): 1.0}).items():
            self.velocity_pdf[self.geometry.bin_index(vx, vy), ix, iy] = p
        self.num_objects = max(self.num_objects, label)

    def terms(
        self, velocities: list[tuple[int, int]], *, horizon: int, radius: float
    ) -> CollisionTerms:
        return collision_terms(
            self.occupancy,
            self.velocity_pdf,
            self.labels,
            num_objects=self.num_objects,
            geometry=self.geometry,
            robot_velocities=torch.tensor(velocities, dtype=torch.int64).reshape(-1, 2),
            horizon_steps=horizon,
            robot_radius_cells=radius,
        )


# --- geometry of the search region ---------------------------------------------------


def test_stencil_of_a_standing_point_robot_is_its_own_cell() -> None:
    assert search_stencil((0, 0), robot_radius_cells=0.0).tolist() == [[0, 0]]


def test_stencil_of_a_standing_half_cell_disc_is_a_plus() -> None:
    # Edge neighbours are at exactly 0.5 (touching counts); diagonals at sqrt(0.5).
    got = {tuple(d) for d in search_stencil((0, 0), robot_radius_cells=0.5).tolist()}
    assert got == {(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)}


def test_stencil_of_a_point_moving_one_cell_covers_both_cells() -> None:
    got = {tuple(d) for d in search_stencil((1, 0), robot_radius_cells=0.0).tolist()}
    assert got == {(0, 0), (1, 0)}


def test_stencil_is_symmetric_under_mirroring() -> None:
    a = {tuple(d) for d in search_stencil((3, 1), robot_radius_cells=1.2).tolist()}
    b = {(-x, y) for x, y in search_stencil((-3, 1), robot_radius_cells=1.2).tolist()}
    c = {(y, x) for x, y in search_stencil((1, 3), robot_radius_cells=1.2).tolist()}
    assert a == b == c


def test_inflated_radius_covers_the_worst_sub_cell_offset() -> None:
    geometry = GridGeometry(
        size_cells=(9, 9), cell_size_m=0.2, step_s=0.1, max_velocity_cells_per_step=1
    )
    assert inflated_radius_cells(0.3, geometry=geometry) == pytest.approx(1.5 + math.sqrt(0.5))


# --- hand-made collisions --------------------------------------------------------------


@pytest.mark.parametrize(
    ("velocity", "cell", "radius"),
    [((2, 0), (7, 0), 1.0), ((0, -3), (0, -8), 1.0), ((1, 0), (4, 0), 0.5), ((2, 2), (6, 6), 0.8)],
)
def test_cell_straight_ahead_is_hit_exactly_when_the_swept_disc_reaches_it(
    velocity: tuple[int, int], cell: tuple[int, int], radius: float
) -> None:
    scene = Scene()
    scene.put(cell, occupancy=1.0, label=1)
    horizon = 5
    cumulative = scene.terms([velocity], horizon=horizon, radius=radius).cumulative[0]
    # By hand: the disc centre moves along the ray through the cell centre; the
    # square's nearest point on that ray is where the ray enters it. Along an
    # axis that is |d| - 1/2; along the diagonal it is the corner, |d| - sqrt(2)/2.
    speed = math.hypot(*velocity)
    half_extent = 0.5 if 0 in velocity else math.sqrt(0.5)
    first_step = math.ceil((math.hypot(*cell) - half_extent - radius) / speed)
    assert 1 <= first_step <= horizon  # the case must be interesting
    expected = torch.tensor([0.0 if t < first_step else 1.0 for t in range(1, horizon + 1)])
    torch.testing.assert_close(cumulative, expected)


def test_cell_beside_the_corridor_is_never_hit() -> None:
    scene = Scene()
    scene.put((4, 3), occupancy=1.0, label=1)  # a radius-1 disc along x touches |y| <= 1 only
    scene.put((-3, 0), occupancy=1.0, label=1)  # behind the robot
    terms = scene.terms([(2, 0)], horizon=5, radius=1.0)
    torch.testing.assert_close(terms.cumulative, torch.zeros(1, 5))


def test_cell_exactly_tangent_to_the_corridor_counts() -> None:
    scene = Scene()
    scene.put((4, 2), occupancy=1.0, label=1)  # its edge y = 1.5: at distance 1.5 of the x axis
    assert float(scene.terms([(2, 0)], horizon=4, radius=1.5).cumulative[0, -1]) == 1.0
    assert float(scene.terms([(2, 0)], horizon=4, radius=1.49).cumulative[0, -1]) == 0.0


def test_moving_obstacle_is_hit_through_the_relative_velocity() -> None:
    # An obstacle 6 cells ahead coming at 2 cells/step: for the standing robot
    # v' = v_r - v_n = (2, 0), and the disc reaches the cell when 2t >= 6 - 0.5 - 1.
    scene = Scene()
    scene.put((6, 0), occupancy=1.0, label=1, velocities={(-2, 0): 1.0})
    cumulative = scene.terms([(0, 0), (0, 2)], horizon=4, radius=1.0).cumulative
    torch.testing.assert_close(cumulative[0], torch.tensor([0.0, 0.0, 1.0, 1.0]))
    # Sidestepping at 2 cells/step takes the robot out of its way in time.
    torch.testing.assert_close(cumulative[1], torch.zeros(4))


def test_free_and_robot_cells_are_never_obstacles() -> None:
    scene = Scene()
    scene.put((1, 0), occupancy=1.0, label=LABEL_FREE)
    scene.put((0, 0), occupancy=1.0, label=2)  # the robot's label is K + 1 with K = 1 below
    scene.put((9, 9), occupancy=1.0, label=1)  # out of reach: only there to make K = 1
    terms = collision_terms(
        scene.occupancy,
        scene.velocity_pdf,
        scene.labels,
        num_objects=1,
        geometry=scene.geometry,
        robot_velocities=torch.tensor([[1, 0], [0, 0]]),
        horizon_steps=3,
        robot_radius_cells=1.0,
    )
    torch.testing.assert_close(terms.cumulative, torch.zeros(2, 3))


# --- how probabilities combine ---------------------------------------------------------


def test_cells_of_one_object_do_not_compound() -> None:
    scene = Scene()
    scene.put((1, 0), occupancy=0.3, label=1)
    scene.put((0, 1), occupancy=0.3, label=1)
    terms = scene.terms([(0, 0)], horizon=1, radius=1.5)
    assert float(terms.cumulative[0, 0]) == pytest.approx(0.3)  # eq. (6): max, not 0.51


def test_two_objects_combine_as_independent() -> None:
    scene = Scene()
    scene.put((1, 0), occupancy=0.3, label=1)
    scene.put((0, 1), occupancy=0.4, label=2)
    terms = scene.terms([(0, 0)], horizon=1, radius=1.5)
    assert float(terms.cumulative[0, 0]) == pytest.approx(1 - 0.7 * 0.6)  # eq. (8)
    torch.testing.assert_close(terms.per_object[0, 0], torch.tensor([0.0, 0.3, 0.4]))


def test_unknown_space_counts_as_one_object() -> None:
    scene = Scene()
    scene.put((1, 0), occupancy=0.3, label=LABEL_UNKNOWN)
    scene.put((0, 1), occupancy=0.3, label=LABEL_UNKNOWN)
    scene.put((-1, 0), occupancy=0.5, label=1)
    terms = scene.terms([(0, 0)], horizon=1, radius=1.5)
    torch.testing.assert_close(terms.per_object[0, 0], torch.tensor([0.3, 0.5]))
    assert float(terms.cumulative[0, 0]) == pytest.approx(1 - 0.7 * 0.5)


def test_exclusive_velocities_of_one_object_add_up() -> None:
    # eq. (7): the cell may move with (0, 0) or (0, -1), both hitting the robot.
    scene = Scene()
    scene.put((0, 1), occupancy=0.6, label=1, velocities={(0, 0): 0.5, (0, -1): 0.5})
    assert float(scene.terms([(0, 0)], horizon=1, radius=1.0).cumulative[0, 0]) == pytest.approx(
        0.6
    )
    # Two cells away, only the half coming closer can touch the robot.
    scene = Scene()
    scene.put((0, 2), occupancy=0.6, label=1, velocities={(0, -1): 0.5, (0, 2): 0.5})
    assert float(scene.terms([(0, 0)], horizon=1, radius=0.6).cumulative[0, 0]) == pytest.approx(
        0.3
    )


def test_cumulative_follows_the_recursion_of_eq_9() -> None:
    scene = Scene()
    scene.put((1, 0), occupancy=0.2, label=1)  # touched every step while standing
    terms = scene.terms([(0, 0)], horizon=4, radius=1.0)
    expected = torch.tensor([1 - 0.8**t for t in range(1, 5)])
    torch.testing.assert_close(terms.cumulative[0], expected)
    torch.testing.assert_close(terms.step[0], torch.full((4,), 0.2))


def test_unknown_and_object_paths_agree() -> None:
    # The same cells scored once as unknown space (dense path) and once as an
    # object (cell-side path) must give the same per-step term.
    rng = np.random.default_rng(5)
    size = (21, 19)
    geometry = GridGeometry(
        size_cells=size, cell_size_m=0.1, step_s=0.1, max_velocity_cells_per_step=2
    )
    occupancy = torch.from_numpy(rng.random(size).astype(np.float32))
    pdf = torch.from_numpy(rng.random((geometry.num_velocity_bins, *size)).astype(np.float32))
    pdf /= pdf.sum(0, keepdim=True)
    region = torch.from_numpy(rng.random(size) < 0.4)
    velocities = torch.from_numpy(rng.integers(-4, 5, size=(12, 2)))
    terms = functools.partial(
        collision_terms,
        occupancy,
        pdf,
        geometry=geometry,
        robot_velocities=velocities,
        horizon_steps=4,
        robot_radius_cells=1.1,
    )
    as_unknown = terms(torch.where(region, 0, -1), num_objects=0)
    as_object = terms(torch.where(region, 1, -1), num_objects=1)
    assert float(as_unknown.per_object[..., 0].max()) > 0.1
    torch.testing.assert_close(as_unknown.per_object[..., 0], as_object.per_object[..., 1])


# --- invariants on random grids --------------------------------------------------------


def _random_inputs(
    seed: int, *, size: tuple[int, int] = (25, 23), max_v: int = 2, objects: int = 4
) -> tuple[GridGeometry, torch.Tensor, torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    geometry = GridGeometry(
        size_cells=size, cell_size_m=0.1, step_s=0.1, max_velocity_cells_per_step=max_v
    )
    occupancy = torch.from_numpy(rng.random(size).astype(np.float32))
    pdf = torch.from_numpy(rng.random((geometry.num_velocity_bins, *size)).astype(np.float32))
    pdf /= pdf.sum(0, keepdim=True)
    labels = torch.from_numpy(rng.integers(-1, objects + 2, size=size))
    return geometry, occupancy, pdf, labels


@pytest.mark.parametrize("seed", range(4))
def test_cumulative_never_decreases_and_stays_a_probability(seed: int) -> None:
    geometry, occupancy, pdf, labels = _random_inputs(seed)
    rng = np.random.default_rng(seed)
    velocities = torch.from_numpy(rng.integers(-5, 6, size=(30, 2)))
    terms = collision_terms(
        occupancy * 0.2,  # keep P away from 1 so that growth is visible
        pdf,
        labels,
        num_objects=4,
        geometry=geometry,
        robot_velocities=velocities,
        horizon_steps=6,
        robot_radius_cells=0.7,
    )
    p = terms.cumulative
    assert bool((p[:, 1:] >= p[:, :-1]).all())
    assert bool((p >= 0).all()) and bool((p <= 1).all())
    assert bool((terms.per_object <= 1).all())
    torch.testing.assert_close(p[:, 0], terms.step[:, 0])


def test_rows_follow_the_order_of_the_robot_velocities() -> None:
    geometry, occupancy, pdf, labels = _random_inputs(9)
    velocities = torch.tensor([[0, 0], [3, -1], [-2, 2], [1, 4]])
    pvo = functools.partial(
        collision_probability,
        occupancy,
        pdf,
        labels,
        num_objects=4,
        geometry=geometry,
        horizon_steps=3,
        robot_radius_cells=0.9,
    )
    a = pvo(robot_velocities=velocities)
    perm = torch.tensor([2, 0, 3, 1])
    torch.testing.assert_close(pvo(robot_velocities=velocities[perm]), a[perm])
    torch.testing.assert_close(pvo(robot_velocities=velocities), a)  # cached plan, same answer


def test_mirrored_world_gives_mirrored_probabilities() -> None:
    # Grid axes are world x then world y: flipping the first axis mirrors x.
    geometry, occupancy, pdf, labels = _random_inputs(11, size=(25, 23))
    side = geometry.velocity_side
    pdf_mirrored = pdf.view(side, side, *geometry.size_cells).flip(0).flip(2).reshape(pdf.shape)
    velocities = torch.tensor([[0, 0], [2, 1], [-3, 0], [1, -2]])
    pvo = functools.partial(
        collision_probability,
        num_objects=4,
        geometry=geometry,
        horizon_steps=3,
        robot_radius_cells=1.0,
    )
    a = pvo(occupancy, pdf, labels, robot_velocities=velocities)
    b = pvo(
        occupancy.flip(0),
        pdf_mirrored,
        labels.flip(0),
        robot_velocities=velocities * torch.tensor([-1, 1]),
    )
    assert float(a.max()) > 0.1
    torch.testing.assert_close(a, b)


def test_velocities_leaving_the_grid_ignore_what_is_off_it() -> None:
    scene = Scene(size=(11, 11), max_v=1)
    scene.put((4, 0), occupancy=1.0, label=1)
    p = scene.terms([(9, 0), (0, 9), (0, 0)], horizon=3, radius=0.5).cumulative
    torch.testing.assert_close(p, torch.tensor([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]))


def test_no_candidates_gives_an_empty_result() -> None:
    scene = Scene()
    p = collision_probability(
        scene.occupancy,
        scene.velocity_pdf,
        scene.labels,
        num_objects=0,
        geometry=scene.geometry,
        robot_velocities=torch.zeros(0, 2, dtype=torch.int64),
        horizon_steps=4,
        robot_radius_cells=1.0,
    )
    assert tuple(p.shape) == (0, 4)


@pytest.mark.parametrize(
    "bad",
    [
        dict(horizon_steps=0),
        dict(robot_radius_cells=-0.1),
        dict(robot_radius_cells=float("nan")),
        dict(num_objects=-1),
        dict(robot_velocities=torch.zeros(3, 3, dtype=torch.int64)),
        dict(occupancy=torch.zeros(5, 5)),
        dict(labels=torch.full((31, 31), 2, dtype=torch.int64)),  # K = 0: labels up to 1
        dict(labels=torch.full((31, 31), -2, dtype=torch.int64)),
    ],
)
def test_bad_arguments_are_refused(bad: dict[str, object]) -> None:
    scene = Scene()
    kwargs: dict[str, object] = dict(
        occupancy=scene.occupancy,
        velocity_pdf=scene.velocity_pdf,
        labels=scene.labels,
        num_objects=0,
        geometry=scene.geometry,
        robot_velocities=torch.zeros(1, 2, dtype=torch.int64),
        horizon_steps=2,
        robot_radius_cells=1.0,
    )
    kwargs.update(bad)
    with pytest.raises(ValueError):
        collision_probability(**kwargs)  # type: ignore[arg-type]


# --- figure 4 of the paper --------------------------------------------------------------


def _figure4_grid(
    seen_radius_cells: float | None,
) -> tuple[GridGeometry, torch.Tensor, torch.Tensor, torch.Tensor]:
    """64x64, V = 3: free space seen within a radius, unknown (0.5, uniform) beyond."""
    geometry = GridGeometry(
        size_cells=(64, 64), cell_size_m=0.1, step_s=0.1, max_velocity_cells_per_step=3
    )
    cx, cy = geometry.center_index
    ix, iy = torch.meshgrid(torch.arange(64) - cx, torch.arange(64) - cy, indexing="ij")
    dist = torch.hypot(ix.float(), iy.float())
    seen = (
        torch.ones(64, 64, dtype=torch.bool)
        if seen_radius_cells is None
        else dist <= seen_radius_cells
    )
    occupancy = torch.where(seen, 0.01, 0.5)
    labels = torch.where(seen, LABEL_FREE, LABEL_UNKNOWN)
    labels[cx, cy] = 1  # the robot's cell: label K + 1 with K = 0
    n = geometry.num_velocity_bins
    pdf = torch.full((n, 64, 64), 1.0 / n)
    return geometry, occupancy, pdf, labels


_FIG4_V = torch.stack(
    torch.meshgrid(torch.arange(-6, 7), torch.arange(-6, 7), indexing="ij"), dim=-1
).reshape(-1, 2)


def _figure4_p(seen_radius_cells: float | None) -> torch.Tensor:
    geometry, occupancy, pdf, labels = _figure4_grid(seen_radius_cells)
    return collision_probability(
        occupancy,
        pdf,
        labels,
        num_objects=0,
        geometry=geometry,
        robot_velocities=_FIG4_V,
        horizon_steps=5,
        robot_radius_cells=1.0,
    ).view(13, 13, 5)  # [vx + 6, vy + 6, t - 1]


@pytest.fixture(scope="module")
def figure4_p() -> torch.Tensor:
    return _figure4_p(8.0)


def test_figure4_probability_grows_with_speed_in_every_direction(figure4_p: torch.Tensor) -> None:
    # Up to T = 3 every search region stays on the 64x64 grid (3 * (6 + 3) + 2 < 32);
    # beyond, the fastest diagonals leave it and lose the off-grid cells.
    for dx, dy in [(1, 0), (0, 1), (-1, 0), (0, -1), (1, 1), (-1, 1), (1, -1), (-1, -1)]:
        ray = torch.stack([figure4_p[6 + k * dx, 6 + k * dy] for k in range(7)])  # [speed, t]
        assert bool((ray[1:, :3] >= ray[:-1, :3] - 1e-6).all()), (dx, dy, ray)
        assert float(ray[-1, 1]) > float(ray[0, 1]) + 0.3  # T = 2
        assert float(ray[-1, 4]) > float(ray[0, 4]) + 0.1  # T = 5


def test_figure4_probability_grows_with_horizon(figure4_p: torch.Tensor) -> None:
    standing = figure4_p[6, 6]
    assert float(standing[4]) > float(standing[1]) > 0.0  # unseen obstacles could come
    assert (
        float(figure4_p[..., 4].mean())
        > float(figure4_p[..., 3].mean())
        > float(figure4_p[..., 1].mean())
    )


def test_figure4_seeing_further_never_raises_the_probability(figure4_p: torch.Tensor) -> None:
    wider = _figure4_p(12.0)
    assert bool((wider <= figure4_p + 1e-6).all())
    assert float(wider[6, 6, 1]) < float(figure4_p[6, 6, 1])


def test_figure4_all_space_seen_free_is_safe_standing_still() -> None:
    p = _figure4_p(None)
    assert float(p[6, 6, -1]) < 1e-3
    assert float(p.max()) < 1e-3


def test_prepare_plan_builds_what_the_call_then_reuses() -> None:
    scene = Scene(size=(17, 19), max_v=1)
    scene.put((3, 0), occupancy=0.7, label=1)
    velocities = torch.tensor([[1, 0], [0, 1], [-1, -1]])
    # Up to 5 cells per step: beyond the 2 V that a kernel serves unasked.
    prepare_plan(
        scene.geometry, robot_velocities=velocities * 5, horizon_steps=3, robot_radius_cells=0.8
    )
    kernel = kernel_for(scene.geometry, robot_radius_cells=0.8, horizon_steps=3)
    assert kernel.max_robot_speed_cells_per_step >= 5
    builds = kernel.table_builds
    p = collision_probability(
        scene.occupancy,
        scene.velocity_pdf,
        scene.labels,
        num_objects=1,
        geometry=scene.geometry,
        robot_velocities=velocities,
        horizon_steps=3,
        robot_radius_cells=0.8,
    )
    assert kernel.table_builds == builds
    # Reached at t = 2 (segment [1, 2] within 0.5 of the cell) and again at t = 3.
    torch.testing.assert_close(p[0], torch.tensor([0.0, 0.7, 1 - 0.3**2]))
    with pytest.raises(ValueError):
        prepare_plan(
            scene.geometry, robot_velocities=velocities, horizon_steps=0, robot_radius_cells=0.8
        )


# --- tables: built once, never on the hot path -----------------------------------------


def _window(center: tuple[int, int], *, accel: int, speed: int) -> torch.Tensor:
    """The dynamic window around ``center``, clipped to ``[-speed, speed]^2``, vx-major."""
    axes = [torch.arange(max(c - accel, -speed), min(c + accel, speed) + 1) for c in center]
    vx, vy = torch.meshgrid(axes[0], axes[1], indexing="ij")
    return torch.stack([vx.reshape(-1), vy.reshape(-1)], dim=1)


def test_no_table_builds_while_the_window_sweeps_the_whole_velocity_range() -> None:
    # A robot that speeds up, turns and brakes across its whole range: every
    # window, from the centre and from stopping points, uses the tables built at
    # construction and builds none.
    geometry, occupancy, pdf, labels = _random_inputs(21, size=(27, 25), max_v=1, objects=3)
    speed, accel = 4, 1
    kernel = PvoKernel(
        geometry, robot_radius_cells=0.9, horizon_steps=3, max_robot_speed_cells_per_step=speed
    )
    assert kernel.table_builds == 1
    centers = [
        (vx if vy % 2 == 0 else -vx, vy)
        for vy in range(-speed, speed + 1)
        for vx in range(-speed, speed + 1)
    ]
    rng = np.random.default_rng(21)
    for center in centers:
        window = _window(center, accel=accel, speed=speed)
        stops = torch.from_numpy(rng.integers(-6, 7, size=window.shape))
        motions = torch.cat([window, torch.zeros_like(window)])
        offsets = torch.cat([torch.zeros_like(window), stops])
        for exclusive in (False, True):
            kernel.terms(
                occupancy,
                pdf,
                labels,
                num_objects=4,
                robot_velocities=motions,
                robot_offsets_cells=offsets,
                exclusive_over_steps=exclusive,
            )
    assert kernel.table_builds == 1


def test_the_shared_kernel_builds_nothing_after_start_up() -> None:
    # What a node does: reserve its range once, then call collision_terms each cycle.
    geometry, occupancy, pdf, labels = _random_inputs(22, size=(23, 21), max_v=1, objects=2)
    corners = torch.tensor([[-5, -5], [5, 5]])
    prepare_plan(geometry, robot_velocities=corners, horizon_steps=2, robot_radius_cells=0.7)
    kernel = kernel_for(geometry, robot_radius_cells=0.7, horizon_steps=2)
    builds = kernel.table_builds
    for vx in range(-5, 6):
        for vy in (-5, 0, 5):
            collision_terms(
                occupancy,
                pdf,
                labels,
                num_objects=4,
                geometry=geometry,
                robot_velocities=_window((vx, vy), accel=2, speed=5),
                horizon_steps=2,
                robot_radius_cells=0.7,
            )
    assert kernel.table_builds == builds


def test_a_kernel_grows_geometrically_past_its_range_and_answers_the_same() -> None:
    geometry, occupancy, pdf, labels = _random_inputs(23, size=(21, 21), max_v=1, objects=2)
    kernel = PvoKernel(
        geometry, robot_radius_cells=1.1, horizon_steps=2, max_robot_speed_cells_per_step=1
    )
    big = PvoKernel(
        geometry, robot_radius_cells=1.1, horizon_steps=2, max_robot_speed_cells_per_step=9
    )
    velocities = torch.tensor([[0, 0], [1, -1]])
    for speed, builds in [(1, 1), (2, 2), (2, 2), (3, 3), (4, 3), (9, 4), (9, 4)]:
        velocities = torch.cat([velocities, torch.tensor([[speed, -speed]])])
        call = functools.partial(
            PvoKernel.terms,
            occupancy=occupancy,
            velocity_pdf=pdf,
            labels=labels,
            num_objects=4,
            robot_velocities=velocities,
        )
        torch.testing.assert_close(call(kernel).cumulative, call(big).cumulative)
        assert kernel.table_builds == builds, speed
    assert kernel.max_robot_speed_cells_per_step >= 9
    assert big.table_builds == 1


@pytest.mark.parametrize("by_bag", [False, True])
def test_both_ways_of_taking_unknown_space_agree(
    by_bag: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The kernel picks cell-by-cell rows or bag look-ups by cost; force each one.
    # Fast candidates on a wide grid: intervals of more than 16 cells take the
    # chunked look-ups of the top level, along x and along y.
    geometry, occupancy, pdf, labels = _random_inputs(24, size=(45, 43), max_v=2, objects=3)
    labels = torch.where(torch.rand(labels.shape) < 0.5, LABEL_UNKNOWN, labels)
    velocities = torch.tensor([[0, 0], [6, 1], [-2, 7], [5, -5], [17, 3], [-4, -18]])
    kernel = PvoKernel(
        geometry, robot_radius_cells=1.3, horizon_steps=3, max_robot_speed_cells_per_step=18
    )
    call = functools.partial(
        kernel.terms, occupancy, pdf, labels, num_objects=4, robot_velocities=velocities
    )
    expected = call()
    monkeypatch.setattr(pvo_module, "_NS_PER_ROW_CELL", 1e9 if by_bag else 0.0)
    got = call()
    assert float(expected.per_object[..., 0].max()) > 0.1
    torch.testing.assert_close(got.per_object, expected.per_object)
    torch.testing.assert_close(got.cumulative, expected.cumulative)


def test_kernel_refuses_bad_arguments() -> None:
    geometry = Scene().geometry
    with pytest.raises(ValueError, match="max_robot_speed"):
        PvoKernel(
            geometry, robot_radius_cells=1.0, horizon_steps=2, max_robot_speed_cells_per_step=-1
        )
    with pytest.raises(ValueError, match="horizon_steps"):
        PvoKernel(
            geometry, robot_radius_cells=1.0, horizon_steps=0, max_robot_speed_cells_per_step=1
        )
    kernel = PvoKernel(
        geometry, robot_radius_cells=1.0, horizon_steps=2, max_robot_speed_cells_per_step=1
    )
    scene = Scene()
    with pytest.raises(ValueError, match="robot_offsets_cells"):
        kernel.terms(
            scene.occupancy,
            scene.velocity_pdf,
            scene.labels,
            num_objects=0,
            robot_velocities=torch.zeros(2, 2, dtype=torch.int64),
            robot_offsets_cells=torch.zeros(3, 2, dtype=torch.int64),
        )
