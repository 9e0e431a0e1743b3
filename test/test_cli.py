"""The command line a new user meets: every --help lists choices and defaults, the banner
tells what runs, score and plot take a run folder, and the headline follows the task."""
import argparse
import contextlib
import importlib.machinery
import importlib.util
import io
import pathlib

from wasser_agent.laws import CONTROLLERS
from wasser_eval.bag import resolve_bag_path
from wasser_eval.score import HEADLINE_KEYS, SCORE_KEYS, headline_keys
from wasser_sim.bridge import bridge_config_from_dict, bridge_scenario
from wasser_sim.scenario import load_scenario

ROOT = pathlib.Path(__file__).resolve().parents[1]
COMMANDS = ('check', 'run', 'ps', 'echo', 'estop', 'score', 'plot', 'sweep', 'replay')


def load_cli():
    loader = importlib.machinery.SourceFileLoader('wasser_cli', str(ROOT / 'scripts' / 'wasser'))
    spec = importlib.util.spec_from_loader('wasser_cli', loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


def help_text(cli, *argv) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        try:
            rc = cli.main([*argv, '--help'])
        except SystemExit as done:
            rc = done.code
    assert rc in (0, None)
    return out.getvalue()


def option_actions(text: str):
    """(flags, help) of each option listed in an argparse help text."""
    rows, current = [], None
    for line in text.splitlines():
        stripped = line.strip()
        if line.startswith('  -') or line.startswith('  ') and stripped.startswith('-'):
            current = [stripped, '']
            rows.append(current)
        elif current is not None and line.startswith('      '):
            current[1] += ' ' + stripped
        elif not line.strip():
            current = None
    return rows


def test_every_help_lists_choices_and_defaults():
    cli = load_cli()
    top = help_text(cli)
    assert 'as they land' not in top
    for command in COMMANDS:
        assert command in top
        text = help_text(cli, command)
        assert text.startswith(f'usage: wasser {command}'), text[:80]
    run = help_text(cli, 'run')
    assert '--controller {' + ','.join(CONTROLLERS) + '}' in run
    assert '--task {rendezvous,formation,target}' in run
    for flag, default in (('--seed', '0'), ('--steps', '600'), ('--robots', '10'),
                          ('--mode', 'lockstep'), ('--noise', '0.05'), ('--duration', '60.0')):
        row = next(r for r in option_actions(run) if r[0].startswith(flag))
        assert 'default' in ' '.join(row) and default in ' '.join(row), row
    # Every option of every parser says what it does.
    for command in COMMANDS:
        for flags, text in option_actions(help_text(cli, command)):
            assert text.strip() or '  ' in flags, (command, flags)


def test_help_formatter_shows_real_defaults_only():
    cli = load_cli()
    parser = argparse.ArgumentParser(formatter_class=cli.HelpFormatter)
    parser.add_argument('--rate', type=float, default=2.5, help='speed')
    parser.add_argument('--name', help='a name')
    parser.add_argument('--flag', action='store_true', help='a flag')
    text = parser.format_help()
    assert 'speed (default: 2.5)' in text
    assert 'default: None' not in text and 'default: False' not in text


def test_banner_of_a_bridge_run_is_the_robots_files():
    cli = load_cli()
    config = bridge_config_from_dict({
        'sensing_range': 1.0, 'v_max': 0.2, 'omega_max': 2.0, 'watchdog_timeout': 0.5,
        'rate': 10.0, 'frame': 'map',
        'robots': {i: {'localization_topic': f'/tb3_{i}/odom', 'localization_type': 'odometry',
                       'command_topic': f'/tb3_{i}/cmd_vel', 'command_type': 'twist'}
                   for i in range(4)}})
    scenario, _ = bridge_scenario(load_scenario(), config, 30.0)
    line = cli._banner(scenario, 'realtime', 42, False, '/tmp/x')
    assert line.startswith('run: 4 robots, ') and '300 steps of 0.1 s' in line
    assert 'realtime' in line and 'lockstep' not in line and '10 robots' not in line
    sim = cli._banner(load_scenario(n_robots=3, steps=50), 'lockstep', 101, True, '/tmp/y')
    assert sim.startswith('run: 3 robots') and '50 steps of 0.033 s' in sim
    assert 'lockstep' in sim and '(loopback only)' in sim


def test_headline_metrics_follow_the_task():
    assert headline_keys('formation')[0] == 'formation_error_final'
    assert 'hcost_final' not in headline_keys('formation')
    assert headline_keys('target')[0] == 'target_time_s'
    assert headline_keys('rendezvous')[:2] == ('hcost_initial', 'hcost_final')
    for keys in HEADLINE_KEYS.values():
        assert set(keys) <= set(SCORE_KEYS) and 'converged' in keys and 'collisions' in keys


def test_a_run_folder_stands_for_its_bag(tmp_path):
    run = tmp_path / 'run'
    (run / 'bag').mkdir(parents=True)
    (run / 'bag' / 'metadata.yaml').write_text('x')
    assert resolve_bag_path(run) == run / 'bag'
    assert resolve_bag_path(run / 'bag') == run / 'bag'
    bare = tmp_path / 'bare'
    bare.mkdir()
    (bare / 'bare.mcap').write_bytes(b'')
    (bare / 'bag').mkdir()
    assert resolve_bag_path(bare) == bare      # a folder holding an MCAP file is the bag
