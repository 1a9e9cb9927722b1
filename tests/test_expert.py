"""The expert driver: quantized output, obstacle avoidance, reaction delay and noise."""

from __future__ import annotations

import pytest

from robot_agent.sim.expert import LEVELS, LINEAR, ExpertDriver
from robot_agent.sim.world import SimWorld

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

    drive(world, 30.0, steer)
    lag = int(0.5 * RATE)
    assert len(set(said)) >= 3
    assert late_said[lag:] == said[:-lag]


def test_noise_is_seeded_and_stays_near_the_clean_decision():
    """Several experts watch one world; one of them (noisy, seed 7) drives it."""
    world = SimWorld("office", 1)
    clean = ExpertDriver(world, reaction_delay_s=0.0, noise=0.0)
    clean_other_seed = ExpertDriver(world, reaction_delay_s=0.0, noise=0.0, seed=9)
    noisy = ExpertDriver(world, reaction_delay_s=0.0, noise=0.5, seed=7)
    noisy_same_seed = ExpertDriver(world, reaction_delay_s=0.0, noise=0.5, seed=7)
    noisy_other_seed = ExpertDriver(world, reaction_delay_s=0.0, noise=0.5, seed=8)
    said: list[tuple[float, ...]] = []

    def steer(t: float) -> float:
        said.append(tuple(e.decide(t) for e in (clean, clean_other_seed, noisy, noisy_same_seed, noisy_other_seed)))
        return said[-1][2]

    drive(world, 25.0, steer)
    c, c9, n7, n7b, n8 = (list(x) for x in zip(*said))
    assert c == c9  # noise 0: the clean decision, whatever the seed
    assert n7 == n7b  # same seed: same choices
    assert n7 != n8  # other seed: other choices
    differ = [(a, b) for a, b in zip(c, n7) if a != b]
    assert 0 < len(differ) < 0.5 * len(c)
