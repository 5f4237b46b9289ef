"""No task instance starts with an object inside another (fvla_drake/tasks/scene_check.py).

The per-task draws here are a CI-sized share of the 10,000 per task that
`benchmarks/initial_penetration.py` checks (see its JSON in results/initial_penetration): at a few
to a few tens of milliseconds per check on one core, 10,000 x 5 do not fit this file's minute.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fvla_drake.seeds import EVAL_SEED_START
from fvla_drake.tasks import TASK_NAMES, get_task
from fvla_drake.tasks.base import TaskInstance, _stable_hash
from fvla_drake.tasks.scene_check import PENETRATION_TOLERANCE_M, penetration_check

DRAWS = {"assemble_gears": 400, "press_bottle": 60, "clean_vase": 60, "clean_board": 60, "retrieve_plate": 60}
"""Seeds per task: assemble_gears, the task whose v1 draws penetrate (about 1 in 80), gets the most."""
UNSOLVABLE_V1_SEED = EVAL_SEED_START + 19
"""assemble_gears' evaluation scene whose v1 gear started 11.7 mm inside the base plate."""


def first_draw(task, seed: int) -> TaskInstance:
    """What v1's `Task.sample` gave: the seed's first draw."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, _stable_hash(task.name)]))
    return TaskInstance(seed=seed, params=task.draw(rng))


@pytest.mark.parametrize("name", TASK_NAMES)
def test_no_sampled_instance_starts_with_an_object_inside_another(name):
    task = get_task(name)
    check = penetration_check(task)
    seeds = list(range(DRAWS[name])) + list(range(EVAL_SEED_START, EVAL_SEED_START + 20))
    bad = {s: str(p[0]) for s in seeds if (p := check.penetrations(task.sample(s)))}
    assert not bad, f"{name}: {len(bad)} sampled instances start penetrating: {dict(list(bad.items())[:5])}"


def test_the_v1_draws_of_assemble_gears_do_penetrate_and_are_redrawn():
    # The check finds the defect it exists for, and sample redraws exactly those seeds.
    task = get_task("assemble_gears")
    check = penetration_check(task)
    found = check.penetrations(first_draw(task, UNSOLVABLE_V1_SEED))
    assert found and "gear_base_plate" in found[0].a + found[0].b and found[0].distance_m < -0.005
    redrawn = task.sample(UNSOLVABLE_V1_SEED)
    assert redrawn.params != first_draw(task, UNSOLVABLE_V1_SEED).params and not check.penetrations(redrawn)
    penetrating = [s for s in range(200) if check.penetrations(first_draw(task, s))]
    assert penetrating == [21, 86, 91, 146, 164], penetrating       # docs/tasks.md's v1 list


@pytest.mark.parametrize("name", TASK_NAMES)
def test_a_seed_whose_first_draw_is_free_keeps_it_exactly(name):
    task = get_task(name)
    check = penetration_check(task)
    for seed in range(8):
        first = first_draw(task, seed)
        if not check.penetrations(first):
            assert task.sample(seed).params == first.params
            assert repr(task.sample(seed).params) == repr(first.params)


def _station_penetrations(task, instance) -> dict[tuple[str, str], float]:
    """The same pairs asked of the trial's own station (build_station, as the runner builds it)."""
    from pydrake.geometry import Role

    from fvla_drake.config import StationConfig
    from fvla_drake.station import build_station
    from fvla_drake.tasks.runner import initial_configuration

    q0 = initial_configuration(task, instance)
    config = dataclasses.replace(StationConfig(), cameras=[], initial_q=tuple(q0),
                                 initial_gripper_opening=task.gripper_opening)
    station = build_station(config, add_objects=lambda plant, parser: task.add_objects(plant, parser, instance),
                            add_systems=lambda builder, st: task.add_systems(builder, st, instance))
    plant = station.plant
    context = station.diagram.CreateDefaultContext()
    pc = plant.GetMyContextFromRoot(context)
    inspector = station.scene_graph.model_inspector()
    robot = {int(b) for b in plant.GetBodyIndices(station.robot)}
    task_ids = {g for g in inspector.GetAllGeometryIds(Role.kProximity) if inspector.GetName(g) != "table"
                and int(plant.GetBodyFromFrameId(inspector.GetFrameId(g)).index()) not in robot}
    out = {}
    for pair in plant.get_geometry_query_input_port().Eval(pc).ComputeSignedDistancePairwiseClosestPoints(0.01):
        if pair.id_A in task_ids or pair.id_B in task_ids:
            out[tuple(sorted((inspector.GetName(pair.id_A), inspector.GetName(pair.id_B))))] = pair.distance
    return out


@pytest.mark.parametrize("name", TASK_NAMES)
def test_the_check_gives_the_distances_of_the_trials_own_station(name):
    # The fast check (one plant per task, re-posed per draw) against the station a trial builds.
    task = get_task(name)
    check = penetration_check(task)
    seeds = [UNSOLVABLE_V1_SEED, 3] if name == "assemble_gears" else [1, 2]
    for seed in seeds:
        instance = first_draw(task, seed)
        expected = _station_penetrations(task, instance)
        got = check.min_distances(instance, 0.01)
        assert set(got) == set(expected), (seed, sorted(set(got) ^ set(expected)))
        for pair, d in expected.items():
            assert got[pair] == pytest.approx(d, abs=1e-9), (seed, pair)
        assert any(d < -PENETRATION_TOLERANCE_M for d in expected.values()) == bool(check.penetrations(instance))


class _GearOnItsPlate(type(get_task("assemble_gears"))):
    max_draws = 5


def test_a_task_whose_draws_always_penetrate_fails_clearly():
    base = get_task("assemble_gears")
    cfg = dataclasses.replace(base.cfg, gear_x_range=(0.60, 0.60), gear_y_range=(-0.02, -0.02),
                              shaft_x_range=(0.60, 0.60), shaft_y_range=(-0.02, -0.02))
    with pytest.raises(ValueError, match=r"task 'assemble_gears' seed 7: every one of 5 draws .*gear_base_plate"):
        _GearOnItsPlate(cfg).sample(7)
