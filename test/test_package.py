"""Package layout (issue 2): ament_python files, console scripts, pins, CI command, DDS default.

The pip path is checked on the installed distribution (the editable install in the test venv);
the colcon path is built in tmp_path by test_workspace.py.
"""

from __future__ import annotations

import argparse
import configparser
import importlib.metadata as md
import os
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import rclpy
from test_runner import NODE, make_bag

from mvg_ros.ros import registry

REPO = Path(__file__).resolve().parents[1]
EXEC_DEPENDS = {
    'rclpy', 'sensor_msgs', 'stereo_msgs', 'geometry_msgs', 'nav_msgs', 'std_msgs', 'diagnostic_msgs',
    'python3-numpy', 'python3-opencv', 'gtsam',
}  # fmt: skip
ROS_PINS = {
    'ros-jazzy-rclpy': '7.1.6',
    'ros-jazzy-common-interfaces': '5.3.6',
    'ros-jazzy-rmw-fastrtps-cpp': '8.4.3',
}


def test_layout_at_the_repo_root():
    for name in ('package.xml', 'setup.py', 'setup.cfg', 'resource/mvg_ros', 'README.md', '.ci/run'):
        assert (REPO / name).is_file(), name
    for name in ('mvg_ros', 'config', 'test', 'bags'):
        assert (REPO / name).is_dir(), name
    assert os.access(REPO / '.ci' / 'run', os.X_OK), '.ci/run must be executable'


def test_package_xml_is_format_3_ament_python_with_the_exec_depends():
    root = ET.parse(REPO / 'package.xml').getroot()
    assert root.tag == 'package' and root.get('format') == '3'
    assert root.findtext('name') == 'mvg_ros'
    assert root.findtext('export/build_type') == 'ament_python'
    depends = {e.text for e in root.findall('exec_depend')}
    assert EXEC_DEPENDS <= depends, f'missing exec_depend: {sorted(EXEC_DEPENDS - depends)}'
    assert root.findtext('version') == md.version('mvg_ros')  # setup.py and package.xml agree


def _landed_scripts():
    """registry.SCRIPTS whose node module exists (a registry entry may precede its module)."""
    import importlib.util

    return {
        script: short
        for script, short in registry.SCRIPTS.items()
        if importlib.util.find_spec(registry.NODES[short].split(':')[0]) is not None
    }


def test_console_scripts_for_every_node_and_the_cli():
    scripts = {e.name: e for e in md.distribution('mvg_ros').entry_points if e.group == 'console_scripts'}
    assert set(registry.SCRIPTS.values()) == set(registry.NODES)  # every node has a script name
    landed = _landed_scripts()
    assert {'disparity_node', 'point_cloud_node', 'stereo_node'} <= set(landed)
    want = {'mvg-ros'} | set(landed)
    assert want <= set(scripts) <= want | set(registry.SCRIPTS)
    assert scripts['mvg-ros'].value == 'mvg_ros.cli:main'
    for script, short in landed.items():
        module = registry.NODES[short].split(':')[0]
        assert scripts[script].value == f'{module}:main', script
        assert callable(scripts[script].load()), script
    bin_dir = Path(sys.executable).parent
    for name in want:  # pip put them in the venv's bin/, not in lib/mvg_ros (setup.cfg is colcon's)
        assert (bin_dir / name).is_file(), bin_dir / name


def test_setup_installs_package_xml_marker_and_every_config_file():
    text = (REPO / 'setup.py').read_text()
    assert "('share/ament_index/resource_index/packages', ['resource/' + PACKAGE])" in text
    assert "('share/' + PACKAGE, ['package.xml'])" in text
    assert "('share/' + PACKAGE + '/config', sorted(glob('config/*.yaml') + glob('config/*.json')))" in text
    assert "('share/' + PACKAGE + '/launch', sorted(glob('launch/*.launch.py')))" in text
    configs = {p.stem for p in (REPO / 'config').glob('*.yaml')}
    assert set(_landed_scripts()) <= configs  # config/<console script>.yaml
    cfg = configparser.ConfigParser()
    cfg.read(REPO / 'setup.cfg')
    assert cfg['develop']['script_dir'] == '$base/lib/mvg_ros'
    assert cfg['install']['install_scripts'] == '$base/lib/mvg_ros'


def test_every_version_pinned_in_requirements_and_installed():
    pins = {}
    for line in (REPO / 'requirements.txt').read_text().splitlines():
        line = line.split('#')[0].strip()
        if line:
            assert re.fullmatch(r'[A-Za-z0-9_.\-]+==[0-9][A-Za-z0-9_.\-]*', line), f'not an exact pin: {line}'
            name, version = line.split('==')
            pins[name.lower()] = version
    for name, version in ROS_PINS.items():
        assert pins[name] == version, name
    for name in ('gtsam', 'opencv-python-headless', 'numpy', 'rosbags'):
        assert name in pins, name
    drift = {name: (v, md.version(name)) for name, v in pins.items() if md.version(name) != v}
    assert drift == {}, f'installed versions differ from requirements.txt: {drift}'


def test_ci_runs_exactly_the_readme_test_command():
    ci = [ln.strip() for ln in (REPO / '.ci' / 'run').read_text().splitlines()]
    commands = [ln for ln in ci if ln and not ln.startswith('#') and not ln.startswith(('set ', 'cd '))]
    assert commands == ['make test']
    readme = (REPO / 'README.md').read_text()
    setup_block = readme.split('```', 2)[1]  # the first code block: the two set-up commands
    readme_commands = [c for c in (ln.split('#')[0].strip() for ln in setup_block.splitlines()) if c]
    assert readme_commands == ['make demo', 'make test']


def test_readme_links_every_docs_page_and_every_link_resolves():
    readme = (REPO / 'README.md').read_text()
    assert len(readme.splitlines()) <= 300
    pages = sorted(p.name for p in (REPO / 'docs').glob('*.md'))
    assert pages and all(f'](docs/{name})' in readme for name in pages), pages
    for path in [REPO / 'README.md', *sorted((REPO / 'docs').glob('*.md'))]:
        for target in re.findall(r'\]\(([^)#\s]+\.md)(?:#[^)]*)?\)', path.read_text()):
            assert (path.parent / target).is_file(), f'{path.name}: broken link {target}'


def test_docs_document_every_node_parameter():
    """Every parameter of config/*.yaml (nested ones by their last name) is named in docs/*.md."""
    import yaml

    docs = ''.join(p.read_text() for p in (REPO / 'docs').glob('*.md'))

    def names(tree, prefix=''):
        for key, value in tree.items():
            if isinstance(value, dict):
                yield from names(value, f'{prefix}{key}.')
            else:
                yield f'{prefix}{key}'

    missing = []
    for config in sorted((REPO / 'config').glob('*.yaml')):
        ((_, body),) = yaml.safe_load(config.read_text()).items()
        missing += [
            f'{config.name}: {name}'
            for name in names(body['ros__parameters'])
            if f'`{name}`' not in docs and f'`{name.rsplit(".", 1)[-1]}`' not in docs
        ]
    assert missing == [], missing


# ------------------------------------------------------------------------------ DDS on loopback
class _Stop(BaseException):
    """Raised by the patched rclpy.init: no DDS participant is ever created in these tests."""


@pytest.fixture
def init_env(monkeypatch):
    """Unset ROS_AUTOMATIC_DISCOVERY_RANGE; rclpy.init records the value in force and stops."""
    seen: list[str | None] = []

    def fake_init(*args, **kwargs):
        seen.append(os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE'))
        raise _Stop

    monkeypatch.delenv('ROS_AUTOMATIC_DISCOVERY_RANGE', raising=False)
    monkeypatch.setattr(rclpy, 'init', fake_init)
    return seen


def _entry_points(tmp_path):
    from mvg_ros import up_cli as up
    from mvg_ros.bag.runner import play_live, run_bag
    from mvg_ros.report.inspect import record_live
    from mvg_ros.ros.node_main import spin_node

    bag = make_bag(tmp_path / 'in', n=2)
    parser = argparse.ArgumentParser()
    up.add_arguments(parser)
    return {
        'node console scripts (spin_node)': lambda: spin_node(object, ['node']),
        'mvg-ros run': lambda: run_bag(bag, tmp_path / 'o1', NODE, progress=False),
        'mvg-ros run --live': lambda: play_live(bag, tmp_path / 'o2', nodes=[NODE], progress=False),
        'mvg-ros up': lambda: up.run(parser.parse_args(['--nodes', NODE])),
        'mvg-ros inspect --live': lambda: record_live(tmp_path / 'o3', 0.5, topics=['/x'], progress=False),
    }


def test_every_entry_point_defaults_to_loopback_before_rclpy_init(init_env, tmp_path):
    for name, call in _entry_points(tmp_path).items():
        os.environ.pop('ROS_AUTOMATIC_DISCOVERY_RANGE', None)
        before = len(init_env)
        with pytest.raises(_Stop):
            call()
        assert len(init_env) == before + 1, f'{name}: rclpy.init not reached'
        # LOCALHOST, or OFF where the lockstep runner shuts discovery off entirely
        assert init_env[-1] in ('LOCALHOST', 'OFF'), f'{name}: discovery range {init_env[-1]!r} at init'


def test_a_range_set_by_the_user_is_kept(init_env, monkeypatch):
    from mvg_ros.ros.node_main import spin_node

    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'SUBNET')  # a robot on its network
    with pytest.raises(_Stop):
        spin_node(object, ['node'])
    assert init_env == ['SUBNET']
