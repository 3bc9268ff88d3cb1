"""How the PVO's answer moves when the same physical scene is rasterised at q and q/2.

Same scene, same tau and T; at q/2 every velocity in cells per step doubles and
so does V. The robot is a disc of radius 0.25 m at the centre of its cell
(no sub-cell offset); each obstacle is a disc, rasterised as certain
(P(Occ) = 1) in every cell its disc overlaps. For each robot velocity the
script prints P_{0:T} at both resolutions and the continuous ground truth:

* deterministic obstacle velocity: the first step of collision (continuous
  geometry, discs, exact motion) against the first step with P_{0:t} > 0.5;
* Gaussian obstacle velocity (sigma in m/s): P_{0:T} against a Monte Carlo
  estimate of P(collision before T tau), sampling the obstacle velocity.

Three radius inflations are compared: none, +0.5 cell, +sqrt(2)/2 cell (the
worst sub-cell offset; what ``pvo.inflated_radius_cells`` returns).

A study of the planner's kernel, so it imports ``services.pvo_planner.pvo`` (its public
``collision_terms``, nothing private): scripts compose cores as the launcher does and are
outside the import contracts (pyproject.toml, ``[tool.importlinter]``).

    .venv/bin/python scripts/cell_size_study.py
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from services.pvo_planner.pvo import collision_terms
from shared.geometry import GridGeometry
from shared.grid import LABEL_FREE

TAU_S = 0.2
HORIZON_STEPS = 5
ROBOT_RADIUS_M = 0.25
HALF_EXTENT_M = 6.4
COARSE_Q_M = 0.2
INFLATIONS = {"none": 0.0, "+0.5": 0.5, "+0.71": math.sqrt(0.5)}


@dataclass(frozen=True, slots=True, kw_only=True)
class Obstacle:
    center_m: tuple[float, float]
    radius_m: float
    velocity_mps: tuple[float, float]
    sigma_mps: float  # 0: the velocity is known exactly


def _grid(
    obstacles: list[Obstacle], *, cell_size_m: float, max_speed_mps: float
) -> tuple[GridGeometry, torch.Tensor, torch.Tensor, torch.Tensor]:
    size = round(2 * HALF_EXTENT_M / cell_size_m) + 1
    v_max = round(max_speed_mps * TAU_S / cell_size_m)
    geometry = GridGeometry(
        size_cells=(size, size),
        cell_size_m=cell_size_m,
        step_s=TAU_S,
        max_velocity_cells_per_step=v_max,
    )
    dx, dy = geometry.cell_centers_m()
    occupancy = np.zeros((size, size))
    labels = np.full((size, size), LABEL_FREE, dtype=np.int64)
    num_n = geometry.num_velocity_bins
    pdf = np.full((num_n, size, size), 1.0 / num_n)
    bins_mps = geometry.velocity_bins() * cell_size_m / TAU_S  # [N, 2]
    for k, ob in enumerate(obstacles, start=1):
        # A cell holds part of the disc iff the disc enters its square.
        gap_x = np.maximum(np.abs(dx - ob.center_m[0]) - cell_size_m / 2, 0.0)
        gap_y = np.maximum(np.abs(dy - ob.center_m[1]) - cell_size_m / 2, 0.0)
        cells = np.hypot(gap_x, gap_y) < ob.radius_m
        occupancy[cells] = 1.0
        labels[cells] = k
        if ob.sigma_mps > 0:
            w = np.exp(
                -((bins_mps - np.array(ob.velocity_mps)) ** 2).sum(1) / (2 * ob.sigma_mps**2)
            )
        else:
            w = np.zeros(num_n)
            vx = round(ob.velocity_mps[0] * TAU_S / cell_size_m)
            vy = round(ob.velocity_mps[1] * TAU_S / cell_size_m)
            w[geometry.bin_index(vx, vy)] = 1.0
        pdf[:, cells] = (w / w.sum())[:, None]
    return (
        geometry,
        torch.from_numpy(occupancy.astype(np.float32)),
        torch.from_numpy(pdf.astype(np.float32)),
        torch.from_numpy(labels),
    )


def _pvo(
    obstacles: list[Obstacle],
    robot_mps: np.ndarray,
    *,
    cell_size_m: float,
    max_speed_mps: float,
    inflation_cells: float,
    compound_steps: bool = True,
) -> np.ndarray:
    """P_{0:t} [R, T]; or, with ``compound_steps=False``, 1 - prod_k (1 - max_t P_t(k)) [R]."""
    geometry, occupancy, pdf, labels = _grid(
        obstacles, cell_size_m=cell_size_m, max_speed_mps=max_speed_mps
    )
    cells_per_step = np.rint(robot_mps * TAU_S / cell_size_m).astype(np.int64)
    terms = collision_terms(
        occupancy,
        pdf,
        labels,
        num_objects=len(obstacles),
        geometry=geometry,
        robot_velocities=torch.from_numpy(cells_per_step),
        horizon_steps=HORIZON_STEPS,
        robot_radius_cells=ROBOT_RADIUS_M / cell_size_m + inflation_cells,
    )
    if compound_steps:
        return terms.cumulative.numpy()
    per_object = terms.per_object[:, :, 1:].amax(dim=1)  # [R, K]: one event per object
    return (1.0 - torch.prod(1.0 - per_object, dim=1)).numpy()


def _first_contact_s(
    relative_pos_m: np.ndarray, relative_v_mps: np.ndarray, reach_m: float
) -> np.ndarray:
    """Earliest s >= 0 with |p + s v| <= reach, or inf; vectorised over rows."""
    p = relative_pos_m
    v = relative_v_mps
    a = (v * v).sum(-1)
    b = 2 * (p * v).sum(-1)
    c = (p * p).sum(-1) - reach_m**2
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (-b - np.sqrt(disc)) / (2 * a)
    s = np.where(c <= 0, 0.0, s)
    return np.where((c <= 0) | ((disc >= 0) & (a > 0) & (s >= 0)), s, np.inf)


def _truth(obstacles: list[Obstacle], robot_mps: np.ndarray, *, samples: int = 4000) -> np.ndarray:
    """Monte Carlo P(collision within T tau) for each robot velocity (independent obstacles)."""
    rng = np.random.default_rng(0)
    free = np.ones(robot_mps.shape[0])
    horizon_s = HORIZON_STEPS * TAU_S
    for ob in obstacles:
        v_o = np.array(ob.velocity_mps) + ob.sigma_mps * rng.standard_normal((samples, 2))
        rel_v = v_o[None, :, :] - robot_mps[:, None, :]  # obstacle relative to robot
        t = _first_contact_s(
            np.array(ob.center_m)[None, None, :], rel_v, ROBOT_RADIUS_M + ob.radius_m
        )
        free *= 1.0 - (t <= horizon_s).mean(axis=1)
    return 1.0 - free


def _first_step(p: np.ndarray) -> list[str]:
    out = []
    for row in p:
        hit = np.flatnonzero(row > 0.5)
        out.append(str(hit[0] + 1) if hit.size else "-")
    return out


def main() -> None:
    torch.manual_seed(0)
    robot_mps = np.array(
        [[0, 0], [1, 0], [2, 0], [1, 1], [2, 1], [1, -1], [0, 1], [-1, 0], [2, 2]], dtype=np.float64
    )
    fine_q = COARSE_Q_M / 2
    print(
        f"tau = {TAU_S} s, T = {HORIZON_STEPS}, robot radius {ROBOT_RADIUS_M} m, "
        f"q = {COARSE_Q_M} m vs {fine_q} m"
    )

    print("\n1) one disc obstacle r = 0.3 m at (2.0, 0.63) m, velocity (-1, 0) m/s known exactly")
    print(
        "   (off-centre by 0.63 m: robot and obstacle pass 0.08 m apart when the robot keeps y = 0)"
    )
    det = [Obstacle(center_m=(2.0, 0.63), radius_m=0.3, velocity_mps=(-1.0, 0.0), sigma_mps=0.0)]
    rel_v = np.array(det[0].velocity_mps)[None, :] - robot_mps
    t_true = _first_contact_s(
        np.array(det[0].center_m)[None, :], rel_v, ROBOT_RADIUS_M + det[0].radius_m
    )
    true_step = [
        str(math.ceil(t / TAU_S - 1e-9)) if t <= HORIZON_STEPS * TAU_S else "-" for t in t_true
    ]
    header = f"{'robot v m/s':>12} {'true step':>9}"
    columns = {}
    for name, infl in INFLATIONS.items():
        for q in (COARSE_Q_M, fine_q):
            p = _pvo(det, robot_mps, cell_size_m=q, max_speed_mps=2.0, inflation_cells=infl)
            columns[f"q={q} {name}"] = _first_step(p)
            header += f" {f'q={q} {name}':>13}"
    print("   first step with P_{0:t} > 0.5 ('-': none within T)")
    print(header)
    for i, v in enumerate(robot_mps):
        line = f"{f'({v[0]:+.0f},{v[1]:+.0f})':>12} {true_step[i]:>9}"
        for col in columns.values():
            line += f" {col[i]:>13}"
        print(line)

    print("\n2) the same obstacle, velocity uncertain: sigma = 0.4 m/s; P_{0:T}")
    unc = [Obstacle(center_m=(2.0, 0.63), radius_m=0.3, velocity_mps=(-1.0, 0.0), sigma_mps=0.4)]
    truth = _truth(unc, robot_mps)
    table = {}
    for name, infl in INFLATIONS.items():
        for q in (COARSE_Q_M, fine_q):
            p = _pvo(unc, robot_mps, cell_size_m=q, max_speed_mps=2.0, inflation_cells=infl)
            table[(name, q)] = p[:, -1]
    header = f"{'robot v m/s':>12} {'MC truth':>9}" + "".join(
        f" {f'q={q} {name}':>13}" for (name, q) in table
    )
    print(header)
    for i, v in enumerate(robot_mps):
        line = f"{f'({v[0]:+.0f},{v[1]:+.0f})':>12} {truth[i]:>9.3f}"
        line += "".join(f" {table[key][i]:>13.3f}" for key in table)
        print(line)

    print("\n3) 30 random scenes: 3 disc obstacles each (r 0.2-0.5 m, 1-4 m away,")
    print("   speed <= 1.5 m/s, sigma 0.2-0.5 m/s); robot velocities as above")
    rng = np.random.default_rng(1)
    stats: dict[str, list[np.ndarray]] = {name: [] for name in INFLATIONS}
    truth_all = []
    coarse_all: dict[str, list[np.ndarray]] = {name: [] for name in INFLATIONS}
    once_all: dict[str, list[np.ndarray]] = {name: [] for name in INFLATIONS}
    fine_all: dict[str, list[np.ndarray]] = {name: [] for name in INFLATIONS}
    for _ in range(30):
        obs = []
        for _k in range(3):
            r = rng.uniform(1.0, 4.0)
            a = rng.uniform(0, 2 * np.pi)
            obs.append(
                Obstacle(
                    center_m=(r * math.cos(a), r * math.sin(a)),
                    radius_m=float(rng.uniform(0.2, 0.5)),
                    velocity_mps=(float(rng.uniform(-1.5, 1.5)), float(rng.uniform(-1.5, 1.5))),
                    sigma_mps=float(rng.uniform(0.2, 0.5)),
                )
            )
        truth_all.append(_truth(obs, robot_mps, samples=2000))
        for name, infl in INFLATIONS.items():
            pc = _pvo(
                obs, robot_mps, cell_size_m=COARSE_Q_M, max_speed_mps=2.0, inflation_cells=infl
            )
            pf = _pvo(obs, robot_mps, cell_size_m=fine_q, max_speed_mps=2.0, inflation_cells=infl)
            coarse_all[name].append(pc[:, -1])
            once_all[name].append(
                _pvo(
                    obs,
                    robot_mps,
                    cell_size_m=fine_q,
                    max_speed_mps=2.0,
                    inflation_cells=infl,
                    compound_steps=False,
                )
            )
            fine_all[name].append(pf[:, -1])
            stats[name].append(np.abs(pc[:, -1] - pf[:, -1]))
    truth_v = np.concatenate(truth_all)
    print(
        f"{'inflation':>10} {'mean|Pq-Pq/2|':>14} {'max|Pq-Pq/2|':>13} {'mean Pq':>8} "
        f"{'mean Pq/2':>10} {'once q/2':>9} {'mean truth':>11} {'safe flips':>11}"
    )
    for name in INFLATIONS:
        d = np.concatenate(stats[name])
        pc = np.concatenate(coarse_all[name])
        pf = np.concatenate(fine_all[name])
        flips = np.mean((pc <= 0.1) != (pf <= 0.1))
        print(
            f"{name:>10} {d.mean():>14.3f} {d.max():>13.3f} {pc.mean():>8.3f} {pf.mean():>10.3f} "
            f"{np.concatenate(once_all[name]).mean():>9.3f} {truth_v.mean():>11.3f} {flips:>10.1%}"
        )
    print("   safe flips: share of (scene, velocity) where P_{0:T} <= 0.1 holds at one q only")
    print("   once q/2: at q/2, each object counted once over the horizon (max over t of P_t(k))")
    print("   instead of eq. (9)'s step-by-step compounding, to show what the compounding adds")


if __name__ == "__main__":
    main()
