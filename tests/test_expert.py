"""The expert driver: quantized output, obstacle avoidance, reaction delay and noise."""

from __future__ import annotations

import importlib.util

import pytest

if importlib.util.find_spec("mujoco") is None:
    pytest.skip("mujoco is not installed", allow_module_level=True)

from robot_agent.sim.expert import LEVELS, LINEAR, ExpertDriver  # noqa: E402
from robot_agent.sim.world import SimWorld  # noqa: E402

RATE = 30.0


def drive(world: SimWorld, seconds: float, steer) -> list[float]:
    """Run the world without rendering, steering with ``steer(t) -> angular``."""
    out = []
    for _ in range(int(seconds * RATE)):
        angular = steer(world.sim_time)
        out.append(angular)
        world.set_command(LINEAR, angular)
        world.advance(1.0 / RATE)
    return out


def test_levels_are_the_papers_quantization():
    assert LEVELS == (-0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3)


@pytest.mark.parametrize("seed", [0, 1])
def test_expert_avoids_obstacles_far_better_than_driving_straight(seed):
    straight = SimWorld("office", seed)
    drive(straight, 60.0, lambda t: 0.0)
    world = SimWorld("office", seed)
    expert = ExpertDriver(world, seed=seed)
    outputs = drive(world, 60.0, expert.decide)
    # Straight ahead ends up pushing against something for a good part of the minute.
    assert straight.collisions >= 1 and straight.collision_time_s > 10.0
    assert world.collisions == 0 and world.collision_time_s == 0.0
    assert world.odometer_m > 5.0  # it kept driving, it did not stall
    assert set(outputs) <= set(LEVELS)
    assert len(set(outputs)) >= 3  # it actually steered


def test_expert_keeps_clear_of_people_in_a_crowd():
    world = SimWorld("crowd", 1)
    expert = ExpertDriver(world, seed=1)
    drive(world, 40.0, expert.decide)
    assert world.collisions == 0


def test_outputs_are_exactly_quantized_even_with_lots_of_noise():
    world = SimWorld("apartment", 2)
    expert = ExpertDriver(world, noise=0.8, seed=5)
    outputs = drive(world, 20.0, expert.decide)
    assert all(a in LEVELS and a == round(a, 1) for a in outputs)


def test_reaction_delay_shifts_the_decisions_by_the_delay():
    """Two experts watch the same world; the late one says what the prompt one said 0.5 s ago."""
    world = SimWorld("office", 3)
    prompt = ExpertDriver(world, reaction_delay_s=0.0, noise=0.0)
    late = ExpertDriver(world, reaction_delay_s=0.5, noise=0.0)
    said, late_said = [], []

    def steer(t: float) -> float:
        late_said.append(late.decide(t))
        said.append(prompt.decide(t))
        return said[-1]

    drive(world, 40.0, steer)
    lag = int(0.5 * RATE)
    assert len(set(said)) >= 3
    assert late_said[lag:] == said[:-lag]


def test_noise_is_seeded_and_stays_near_the_clean_decision():
    runs = []
    for noise, seed in ((0.0, 0), (0.5, 7), (0.5, 7), (0.5, 8)):
        world = SimWorld("warehouse", 1)
        clean = ExpertDriver(world, reaction_delay_s=0.0, noise=0.0)
        noisy = ExpertDriver(world, reaction_delay_s=0.0, noise=noise, seed=seed)
        pairs = []

        def steer(t: float) -> float:
            pairs.append((clean.decide(t), noisy.decide(t)))
            return pairs[-1][1]

        drive(world, 30.0, steer)
        runs.append(pairs)
    assert all(c == n for c, n in runs[0])  # noise 0: exactly the clean decision
    assert runs[1] == runs[2]  # same seed: same run
    assert runs[1] != runs[3]  # other seed: another run
    differ = [(c, n) for c, n in runs[1] if c != n]
    assert 0 < len(differ) < 0.5 * len(runs[1])
