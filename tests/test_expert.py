"""The expert driver: quantized output, obstacle avoidance, reaction delay and noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot_agent.sim.expert import LEVELS, LINEAR, MEMORY_S, ExpertDriver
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


def test_an_unknown_view_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown expert view 'xray'"):
        ExpertDriver(SimWorld("empty_room", 0), view="xray")


def test_the_camera_view_sees_the_wall_ahead_and_nothing_behind_or_beyond_it():
    """empty_room: a 6 x 6 m box, robot at the centre facing +x; the wall's inner face is at x = 3."""
    world = SimWorld("empty_room", 0)
    expert = ExpertDriver(world, view="camera")
    query = np.array([[1.5, 0.0],    # ahead, in the open: seen free
                      [2.9, 0.0],    # ahead, just short of the wall: seen free
                      [3.5, 0.0],    # beyond the wall: hidden
                      [-1.5, 0.0],   # behind the robot: outside the view
                      [0.5, 1.5]])   # to the left, outside the 65 degree field of view
    surface, people, known = expert._camera_view(0.0, 0.0, 0.0, query)
    assert known.tolist() == [True, True, False, False, False]
    assert len(people) == 0
    # Every surface point lies on the wall ahead, across the field of view and no wider.
    assert np.allclose(surface[:, 0], 3.0, atol=0.01)
    half_width = (3.0 - 0.16) * math.tan(math.radians(32.5))
    assert np.abs(surface[:, 1]).max() == pytest.approx(half_width, abs=0.03)


def test_the_camera_view_does_not_see_people_behind_the_robot():
    world = SimWorld("crowd", 1)
    expert = ExpertDriver(world, view="camera")
    pos, _ = world.people_state()
    x, y, _ = world.pose()
    # Face each person in turn: seen. Turn away: not seen.
    toward = [math.atan2(p[1] - y, p[0] - x) for p in pos]
    first_seen = [expert._camera_view(x, y, a, np.zeros((0, 2)))[1] for a in toward]
    away = [expert._camera_view(x, y, a + math.pi, np.zeros((0, 2)))[1] for a in toward]
    unoccluded = [i for i, v in enumerate(first_seen) if v[i]]
    assert len(unoccluded) >= len(pos) // 2  # most people are in plain sight of the spawn point
    assert not any(away[i][i] for i in unoccluded)


@pytest.mark.parametrize("preset", ["office", "crowd"])
def test_the_camera_view_expert_also_drives_clear(preset):
    world = SimWorld(preset, 1)
    expert = ExpertDriver(world, seed=1, view="camera")
    outputs = drive(world, 40.0, expert.decide)
    assert world.collisions == 0
    assert world.odometer_m > 3.5
    assert set(outputs) <= set(LEVELS)


def test_a_wider_camera_view_sees_beside_the_robot():
    """The field of view is a parameter: at 180 degrees the point to the left is seen, at 65 it is not."""
    world = SimWorld("empty_room", 0)
    side = np.array([[0.5, 1.5]])
    assert not ExpertDriver(world, view="camera")._camera_view(0.0, 0.0, 0.0, side)[2][0]
    assert ExpertDriver(world, view="camera", fov_deg=180.0)._camera_view(0.0, 0.0, 0.0, side)[2][0]
    with pytest.raises(ValueError, match="fov_deg"):
        ExpertDriver(world, view="camera", fov_deg=0.0)


def test_the_camera_memory_view_keeps_a_wall_that_left_the_frame_for_memory_s():
    """At (2, 0) facing +x it sees the wall at x = 3; turned to -x, the plain camera view has
    forgotten it, the remembering one still holds it, until MEMORY_S of sim time has passed."""
    world = SimWorld("empty_room", 0)
    plain = ExpertDriver(world, view="camera")
    memory = ExpertDriver(world, view="camera-memory")
    assert plain.memory_s == 0.0 and memory.memory_s == MEMORY_S
    none = np.zeros((0, 2))
    for expert in (plain, memory):
        expert._remember(expert._camera_view(2.0, 0.0, 0.0, none)[0], 2.0, 0.0)
    world.advance(1.0)
    behind = [e._remember(e._camera_view(2.0, 0.0, math.pi, none)[0], 2.0, 0.0) for e in (plain, memory)]
    assert (behind[0][:, 0] < 0).all()  # only the far side of the room, now in view
    assert np.isclose(behind[1][:, 0], 3.0, atol=0.01).sum() >= 50  # the wall ahead, remembered
    # Out of reach (4 m away at -2, 0), the remembered wall cannot change a plan and is left out.
    far = memory._remember(memory._camera_view(-2.0, 0.0, math.pi, none)[0], -2.0, 0.0)
    assert (far[:, 0] < 0).all()
    world.advance(MEMORY_S)
    later = memory._remember(memory._camera_view(2.0, 0.0, math.pi, none)[0], 2.0, 0.0)
    assert (later[:, 0] < 0).all()  # forgotten
    with pytest.raises(ValueError, match="memory_s"):
        ExpertDriver(world, view="camera", memory_s=-1.0)


def test_the_camera_memory_expert_drives_clear_where_people_move():
    world = SimWorld("crowd", 1)
    expert = ExpertDriver(world, seed=1, view="camera-memory")
    drive(world, 40.0, expert.decide)
    assert world.collisions == 0
    assert world.odometer_m > 3.5


def test_every_entry_point_offers_every_view():
    """The command lines, the DAgger API and the dagger loop all take the expert's views by name."""
    import typing

    import click

    from robot_agent.cli import agent as agent_main
    from robot_agent.sim.views import VIEWS
    from server.cli.dagger import dagger as dagger_cmd
    from server.cli.sessions import record_cmd
    from server.routes.runs import DaggerRequest

    assert typing.get_args(DaggerRequest.model_fields["expert_view"].annotation) == VIEWS
    for cmd in (agent_main, dagger_cmd, record_cmd):
        option = next(p for p in cmd.params if p.name == "expert_view")
        assert isinstance(option.type, click.Choice) and tuple(option.type.choices) == VIEWS
