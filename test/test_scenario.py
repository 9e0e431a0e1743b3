"""Scenarios: defaults, validation with the field named, and the agents' configuration."""
import dataclasses

import pytest

from wasser_agent.agent_core import AgentConfig
from wasser_sim.scenario import ScenarioError, agent_config, load_scenario
from wasser_sim.world import World


def test_scenario_and_agent_defaults_agree():
    """A node started without a parameter file behaves like the default scenario."""
    derived = agent_config(load_scenario())
    defaults = AgentConfig()
    for f in dataclasses.fields(AgentConfig):
        if f.name == 'max_neighbors':
            continue
        assert getattr(derived, f.name) == getattr(defaults, f.name), f.name


@pytest.mark.parametrize('overrides, field', [
    ({'controller': 'pid'}, 'controller'),
    ({'sensing_range': -1.0}, 'sensing_range'),
    ({'n_robots': 400}, 'n_robots'),
    ({'eps': 0.7}, 'eps'),
    ({'initial_poses': [[0, 0, 0], [0.05, 0, 0]], 'n_robots': 2}, 'initial_poses'),
    ({'nosie': 0.1}, 'nosie'),
    ({'frame': ''}, 'frame'),
    ({'frame': '/map'}, 'frame'),
    ({'frame': 'my map'}, 'frame'),
    ({'frame': 3}, 'frame'),
    ({'task': 'formation', 'formation_slots': [0, 1, 2]}, 'formation_slots'),
    ({'n_robots': 3, 'formation_slots': [0, 1, 1]}, 'formation_slots'),
    ({'n_robots': 3, 'formation_slots': [0, 1, 2.0]}, 'formation_slots'),
    ({'formation_centre': [0.0]}, 'formation_centre'),
    ({'formation_centre': [1.2, 0.0], 'formation_radius': 0.5}, 'formation_centre'),
])
def test_bad_fields_are_named(overrides, field):
    with pytest.raises(ScenarioError) as err:
        load_scenario(**overrides)
    assert err.value.field == field
    assert repr(field) in str(err.value)


def test_bad_yaml_file_is_a_scenario_error(tmp_path):
    path = tmp_path / 'bad.yaml'
    path.write_text('n_robots: [1, 2\n')
    with pytest.raises(ScenarioError):
        load_scenario(str(path))


def test_the_frame_reaches_the_agents_config():
    from wasser_sim.scenario import agent_config
    assert load_scenario().frame == 'map'          # REP 105's world-fixed frame
    assert agent_config(load_scenario(frame='odom')).frame == 'odom'


@pytest.mark.parametrize('n', [2, 10, 50])
def test_random_initial_poses_satisfy_assumption_2_and_connect(n):
    from wasser_eval.metrics import adjacency, n_components
    from wasser_sim.scenario import initial_separation
    import numpy as np
    s = load_scenario(n_robots=n, seed=7)
    p = World(s).positions
    d = np.linalg.norm(p[:, None] - p[None], axis=-1) + 1e9 * np.eye(n)
    assert d.min() >= initial_separation(s)
    assert n_components(adjacency(p, s.sensing_range)) == 1


def test_formation_slots_follow_the_initial_directions_and_reach_the_agents():
    """Unset, a formation's slots come from the initial poses (the runners resolve them
    once); set, they are kept; other tasks are untouched."""
    from wasser_agent.laws import assign_circle_slots
    from wasser_sim.scenario import with_formation_slots
    s = load_scenario(n_robots=6, task='formation', seed=2)
    poses = World(s).poses
    resolved = with_formation_slots(s, poses)
    assert resolved.formation_slots == list(assign_circle_slots(poses[:, :2], 0.5))
    assert agent_config(resolved).formation_slots == tuple(resolved.formation_slots)
    assert with_formation_slots(resolved, poses[::-1]) is resolved
    rendezvous = load_scenario(n_robots=6, seed=2)
    assert with_formation_slots(rendezvous, poses) is rendezvous
    assert agent_config(rendezvous).formation_slots == ()
