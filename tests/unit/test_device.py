"""Where the planner and the estimator compute: ``--device`` honoured, or refused at start.

* The planner given ``device="cpu"`` decides exactly as the default, on random grids.
* On a CUDA device (skipped without one) the PVO and the planner give the CPU's answers,
  up to float round-off, and the decision's tensors come back on the CPU.
* A kernel call allocates nothing off the kernel's device (checked on the CPU, where
  CI runs, so that the CUDA path cannot regress unseen).
* An unusable device (a malformed name, CUDA where there is none, a CUDA index beyond
  the machine's, CUDA for a differential-drive robot) is refused by the services'
  ``prepare`` (exit 2 through the config-error path) and by ``pvonav bench``, with the
  option and the value in the message.
"""

from __future__ import annotations

import argparse
import functools
import io
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, ClassVar

import pytest
import torch
from torch.overrides import TorchFunctionMode

from services.bof_estimator import node as estimator_node
from services.bof_estimator.config import EstimatorConfig
from services.launcher.bench import run_bench
from services.pvo_planner import node as planner_node
from services.pvo_planner.config import PlannerConfig
from services.pvo_planner.control import Decision
from services.pvo_planner.diff_drive import UnicycleDecision
from services.pvo_planner.planner import Planner, planner_device
from services.pvo_planner.pvo import collision_terms, kernel_device, kernel_for
from shared.config import ConfigError, load_config_file
from shared.devices import parse_device, usable_device
from shared.geometry import GridGeometry
from shared.grid import LABEL_FREE, LABEL_UNKNOWN, DynamicGrid
from shared.scenario import Scenario, load_scenario, with_overrides

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")

REPO = Path(__file__).resolve().parents[2]


def random_grid(geometry: GridGeometry, *, seed: int, num_objects: int = 5) -> DynamicGrid:
    """Mostly free space, some unknown, ``num_objects`` labels scattered, the robot in the
    middle; occupancy and velocity histograms random."""
    gen = torch.Generator().manual_seed(seed)
    nx, ny = geometry.size_cells
    n = geometry.num_velocity_bins
    kind = torch.rand((nx, ny), generator=gen)
    labels = torch.full((nx, ny), LABEL_FREE, dtype=torch.int64)
    labels[kind > 0.8] = LABEL_UNKNOWN
    objects = kind > 0.95
    labels[objects] = torch.randint(1, num_objects + 1, (int(objects.sum()),), generator=gen)
    cx, cy = geometry.center_index
    labels[cx - 1 : cx + 2, cy - 1 : cy + 2] = num_objects + 1  # the robot
    occupancy = torch.rand((nx, ny), generator=gen) * 0.1
    occupancy[labels >= 1] = 0.5 + 0.5 * torch.rand((int((labels >= 1).sum()),), generator=gen)
    occupancy[labels == LABEL_UNKNOWN] = 0.5
    pdf = torch.rand((n, nx, ny), generator=gen) ** 4
    return DynamicGrid(
        geometry=geometry,
        origin_cell=(0, 0),
        occupancy=occupancy,
        velocity_pdf=pdf / pdf.sum(0),
        labels=labels,
        num_objects=num_objects,
    )


SCENARIOS = ["crossroad", "suite/corridor_2m"]  # the paper's rule, pvonav's


def decide(planner: Planner, scenario: Scenario, grid: DynamicGrid, *, velocity_mps: float) -> Any:
    return planner.decide_at(
        grid,
        robot_position_m=scenario.robot.start_m,
        robot_yaw_rad=scenario.robot.start_yaw_rad,
        velocity_mps=(0.0, velocity_mps),
        angular_radps=0.0,
    )


def assert_same_decision(a: Decision | UnicycleDecision, b: Decision | UnicycleDecision) -> None:
    assert isinstance(a, Decision) and isinstance(b, Decision)
    assert a.velocity_cells_per_step == b.velocity_cells_per_step
    assert (a.braked, a.evasive, a.chosen_index, a.num_safe) == (
        b.braked,
        b.evasive,
        b.chosen_index,
        b.num_safe,
    )
    for name in ("candidates", "p_collision", "t_coll_steps", "t_safe_steps", "safe", "utility"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert (a.risk is None) == (b.risk is None)
    if a.risk is not None and b.risk is not None:
        assert torch.equal(a.risk, b.risk)


# --- the CPU given explicitly is the default -------------------------------------------


@pytest.mark.parametrize("name", SCENARIOS)
def test_the_planner_on_the_cpu_given_explicitly_decides_as_the_default(name: str) -> None:
    scenario = load_scenario(name)
    default = Planner(scenario)
    explicit = Planner(scenario, device="cpu")
    assert default.device == explicit.device == torch.device("cpu")
    for seed, speed_mps in [(0, 0.0), (1, 0.5), (2, 1.0)]:
        grid = random_grid(scenario.geometry, seed=seed)
        a = decide(default, scenario, grid, velocity_mps=speed_mps)
        b = decide(explicit, scenario, grid, velocity_mps=speed_mps)
        assert_same_decision(a, b)
        assert a.p_collision.device.type == "cpu"


def test_cpu_names_one_kernel() -> None:
    geometry = GridGeometry(
        size_cells=(21, 21), cell_size_m=0.1, step_s=0.1, max_velocity_cells_per_step=1
    )
    same = functools.partial(kernel_for, geometry, robot_radius_cells=0.8, horizon_steps=2)
    kernel = same()
    for device in ("cpu", "cpu:0", torch.device("cpu")):
        assert kernel_device(device) == torch.device("cpu")
        assert same(device=device) is kernel


class _Factories(TorchFunctionMode):
    """Records the tensor factories called without a ``device``."""

    WATCHED: ClassVar = frozenset(
        {torch.zeros, torch.ones, torch.full, torch.empty, torch.arange, torch.tensor}
    )

    def __init__(self) -> None:
        super().__init__()
        self.without_device: list[str] = []

    def __torch_function__(
        self,
        func: Callable[..., Any],
        types: Sequence[type],
        args: Sequence[Any] = (),
        kwargs: dict[str, Any] | None = None,
    ) -> Any:
        kwargs = kwargs or {}
        if func in self.WATCHED and "device" not in kwargs:
            self.without_device.append(getattr(func, "__name__", repr(func)))
        return func(*args, **kwargs)


def test_a_kernel_call_allocates_nothing_off_its_device() -> None:
    # Every tensor a call makes names the kernel's device: what lets the same code run
    # on CUDA. Both ways of taking unknown space's maxima (a window: cell by cell; the
    # full map: by bag), objects, offsets and the exclusive terms.
    geometry = GridGeometry(
        size_cells=(61, 61), cell_size_m=0.1, step_s=0.1, max_velocity_cells_per_step=2
    )
    grid = random_grid(geometry, seed=3)
    span = torch.arange(-6, 7)
    full = torch.cartesian_prod(span, span)
    window = torch.cartesian_prod(torch.arange(0, 3), torch.arange(-1, 2))
    kernel_for(geometry, robot_radius_cells=1.2, horizon_steps=4, max_robot_speed_cells_per_step=6)
    for velocities, offsets in [
        (full, None),
        (window, None),
        (window, torch.randint(-3, 4, window.shape, generator=torch.Generator().manual_seed(0))),
    ]:
        watch = _Factories()
        with watch:
            collision_terms(
                grid.occupancy,
                grid.velocity_pdf,
                grid.labels,
                num_objects=grid.num_objects,
                geometry=geometry,
                robot_velocities=velocities,
                robot_offsets_cells=offsets,
                horizon_steps=4,
                robot_radius_cells=1.2,
                exclusive_over_steps=True,
            )
        assert watch.without_device == []


# --- CUDA, where there is one -----------------------------------------------------------


@needs_cuda
def test_the_pvo_on_cuda_gives_the_cpus_terms() -> None:
    geometry = GridGeometry(
        size_cells=(61, 61), cell_size_m=0.1, step_s=0.1, max_velocity_cells_per_step=2
    )
    span = torch.arange(-6, 7)
    full = torch.cartesian_prod(span, span)
    window = torch.cartesian_prod(torch.arange(0, 3), torch.arange(-1, 2))
    gen = torch.Generator().manual_seed(1)
    for seed in range(3):
        grid = random_grid(geometry, seed=seed)
        on_cuda = [t.cuda() for t in (grid.occupancy, grid.velocity_pdf, grid.labels)]
        for velocities, offsets in [
            (full, None),
            (window, None),
            (window, torch.randint(-3, 4, window.shape, generator=gen)),
        ]:
            kwargs: dict[str, Any] = {
                "num_objects": grid.num_objects,
                "geometry": geometry,
                "robot_velocities": velocities,
                "robot_offsets_cells": offsets,
                "horizon_steps": 4,
                "robot_radius_cells": 1.2,
                "exclusive_over_steps": True,
            }
            cpu = collision_terms(grid.occupancy, grid.velocity_pdf, grid.labels, **kwargs)
            gpu = collision_terms(*on_cuda, **kwargs)
            for name in ("per_object", "step", "cumulative", "per_object_prefix"):
                value = getattr(gpu, name)
                assert value.device.type == "cpu"  # where the candidates are
                torch.testing.assert_close(value, getattr(cpu, name))
    assert kernel_for(geometry, robot_radius_cells=1.2, horizon_steps=4, device="cuda").device == (
        torch.device("cuda", torch.cuda.current_device())
    )


@needs_cuda
@pytest.mark.parametrize("name", SCENARIOS)
def test_the_planner_on_cuda_decides_as_on_the_cpu(name: str) -> None:
    scenario = load_scenario(name)
    cpu = Planner(scenario)
    gpu = Planner(scenario, device="cuda")
    assert gpu.device.type == "cuda"
    for seed, speed_mps in [(0, 0.0), (1, 0.5), (2, 1.0)]:
        grid = random_grid(scenario.geometry, seed=seed)
        a = decide(cpu, scenario, grid, velocity_mps=speed_mps)
        b = decide(gpu, scenario, grid, velocity_mps=speed_mps)
        assert isinstance(a, Decision) and isinstance(b, Decision)
        # Sums over bins and objects may add in another order on the GPU: the terms
        # agree to round-off; on random grids no risk lies that close to P_safe, so
        # the choice is the same.
        assert b.p_collision.device.type == "cpu"
        torch.testing.assert_close(b.p_collision, a.p_collision)
        if a.risk is not None and b.risk is not None:
            torch.testing.assert_close(b.risk, a.risk)
        assert torch.equal(b.safe, a.safe)
        assert b.velocity_cells_per_step == a.velocity_cells_per_step
        assert (b.chosen_index, b.braked) == (a.chosen_index, a.braked)


# --- refused at start ---------------------------------------------------------------------


@pytest.fixture
def no_cuda(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


@pytest.fixture
def one_cuda_device(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)


@pytest.mark.parametrize("name", ["gpu", "cuda:x", "CUDA", "meta", "mps"])
@pytest.mark.parametrize("config", [PlannerConfig, EstimatorConfig])
def test_a_device_name_of_the_wrong_form_is_a_config_error(name: str, config: type) -> None:
    with pytest.raises(ConfigError, match=rf"command-line overrides\): device '{name}'"):
        load_config_file(config, None, overrides={"device": name})


def test_a_config_names_a_device_this_machine_may_lack(no_cuda: None) -> None:
    # pvonav up reads the configs of services on other hosts: only the form is checked.
    assert PlannerConfig(device="cuda:1").device == "cuda:1"
    assert EstimatorConfig(device="cuda").device == "cuda"
    assert parse_device("cuda:1") == torch.device("cuda", 1)


def test_cuda_where_there_is_none_is_refused(no_cuda: None) -> None:
    with pytest.raises(ValueError, match=r"^--device 'cuda': CUDA is not available here"):
        usable_device("cuda", option="--device")
    with pytest.raises(ValueError, match=r"^device 'cuda': CUDA is not available here"):
        Planner(load_scenario("crossroad"), device="cuda")


def test_a_cuda_index_beyond_the_machines_is_refused(one_cuda_device: None) -> None:
    assert usable_device("cuda:0") == torch.device("cuda", 0)
    with pytest.raises(ValueError, match=r"'cuda:1': this machine has 1 CUDA device\(s\)"):
        usable_device("cuda:1")


def test_a_differential_drive_robot_plans_on_the_cpu_only(one_cuda_device: None) -> None:
    diff_drive = with_overrides(load_scenario("crossroad"), robot_kind="diff_drive")
    assert planner_device(diff_drive, "cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match=r"^--device 'cuda': a differential-drive robot"):
        planner_device(diff_drive, "cuda", option="--device")


def prepare_of(node: Any, argv: list[str], monkeypatch: pytest.MonkeyPatch) -> Callable[[], object]:
    """The service's own ``prepare`` with its own parser's arguments (no bus, no logging)."""
    captured: dict[str, Any] = {}

    def run_service(_service: str, *, parser: argparse.ArgumentParser, **kwargs: Any) -> int:
        captured["prepare"] = kwargs["prepare"]
        captured["args"] = parser.parse_args(kwargs["argv"])
        return 0

    monkeypatch.setattr(node, "run_service", run_service)
    node.main(argv)
    return lambda: captured["prepare"](captured["args"])


@pytest.mark.parametrize("node", [planner_node, estimator_node])
def test_prepare_refuses_an_unusable_device_naming_the_option(
    node: Any, no_cuda: None, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    with pytest.raises(ValueError, match=r"^--device 'cuda': CUDA is not available here"):
        prepare_of(node, ["--insecure", "--device", "cuda"], monkeypatch)()
    with pytest.raises(ConfigError, match=r"device 'gpu' is not a torch device name"):
        prepare_of(node, ["--insecure", "--device", "gpu"], monkeypatch)()
    path = tmp_path / "service.toml"
    path.write_text('device = "cuda:0"\n')
    with pytest.raises(ValueError, match=rf"^{path}: device 'cuda:0': CUDA is not available"):
        prepare_of(node, ["--insecure", "--config", str(path)], monkeypatch)()
    prepare_of(node, ["--insecure", "--device", "cpu"], monkeypatch)()  # and cpu is fine


def test_prepare_refuses_cuda_for_a_differential_drive_robot(
    one_cuda_device: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    argv = ["--insecure", "--device", "cuda", "--robot-kind", "diff_drive"]
    with pytest.raises(ValueError, match=r"^--device 'cuda': a differential-drive robot"):
        prepare_of(planner_node, argv, monkeypatch)()


@pytest.mark.parametrize("service", ["pvo_planner", "bof_estimator"])
def test_the_service_exits_2_on_an_unusable_device(service: str) -> None:
    # As a process: the refusal is one log line and exit status 2, before any bus.
    # (No machine has a hundredth CUDA device.)
    done = subprocess.run(
        [sys.executable, "-m", f"services.{service}", "--insecure", "--device", "cuda:99"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2, done.stderr
    assert "refused configuration: --device 'cuda:99': " in done.stderr
    assert "Traceback" not in done.stderr


def test_bench_refuses_an_unusable_device(no_cuda: None, tmp_path: Path) -> None:
    err = io.StringIO()
    out = tmp_path / "bench.json"
    code = run_bench(out=out, threads=1, repeats=1, quick=True, device="cuda", stderr=err)
    assert code == 2
    assert "--device 'cuda': CUDA is not available here" in err.getvalue()
    assert not out.exists()
