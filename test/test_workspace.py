"""The ROS-workspace path: `colcon build` in tmp_path, and launch/stereo.launch.py against a stand-in."""

from __future__ import annotations

import importlib.metadata as md
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from launch_standin.evaluate import describe, load

REPO = Path(__file__).resolve().parents[1]
LAUNCH = Path('launch') / 'stereo.launch.py'
NODES = ('disparity_node', 'point_cloud_node', 'stereo_odometry_node')
#: what setup.py needs to build (the tests and sample bags are not part of the package)
PACKAGE_FILES = (
    'setup.py',
    'setup.cfg',
    'package.xml',
    'README.md',
    'resource',
    'mvg_ros',
    'config',
    'launch',
)


def _console_scripts():
    return {e.name for e in md.distribution('mvg_ros').entry_points if e.group == 'console_scripts'}


def _check_launch(share: Path):
    """Every executable is a console script, every parameter file exists and is for that node."""
    scripts = _console_scripts()
    declared, nodes = describe(load(share / LAUNCH), {'mvg_ros': share})
    assert {'namespace', 'use_sim_time', 'rectify', 'disparity', 'point_cloud', 'odometry', 'left_image',
            'right_image', 'left_camera_info', 'right_camera_info', 'left_color_image'} <= set(declared)
    assert [n['executable'] for n in nodes] == list(NODES)
    for node in nodes:
        assert node['package'] == 'mvg_ros' and node['executable'] in scripts
        assert node['namespace'] == 'stereo'
        files = [p for p in node['parameters'] if isinstance(p, Path)]
        assert len(files) == 1 and files[0].is_file(), files
        assert files[0].parent == share / 'config'
        content = yaml.safe_load(files[0].read_text())
        assert (
            list(content) == [f'/**/{node["name"]}'] and 'ros__parameters' in content[f'/**/{node["name"]}']
        )
        assert {'use_sim_time': 'false', 'rectify': 'false'} in node['parameters']
        # by default the inputs keep their names (identity remaps)
        assert all(a == b for a, b in node['remappings']), node['remappings']
    # the arguments change what starts
    _, nodes = describe(
        load(share / LAUNCH),
        {'mvg_ros': share},
        {'namespace': 'front', 'odometry': 'false', 'use_sim_time': 'true'},
    )
    assert [n['executable'] for n in nodes] == list(NODES[:2])
    assert all(n['namespace'] == 'front' and n['parameters'][1]['use_sim_time'] == 'true' for n in nodes)
    mine = share / 'my_disparity.yaml'
    _, nodes = describe(load(share / LAUNCH), {'mvg_ros': share}, {'disparity_params_file': str(mine)})
    assert nodes[0]['parameters'][0] == mine
    return nodes


def test_launch_file_in_the_source_tree():
    _check_launch(REPO)  # config/ and launch/ sit at the repo root as they do under share/mvg_ros


ZED = {  # a ZED camera's rectified grey pair, as its wrapper publishes it
    'left_image': '/zed/zed_node/left/image_rect_gray',
    'right_image': '/zed/zed_node/right/image_rect_gray',
    'left_camera_info': '/zed/zed_node/left/camera_info',
    'right_camera_info': '/zed/zed_node/right/camera_info',
}


def test_launch_remaps_a_camera_driver_onto_every_node():
    _, nodes = describe(load(REPO / LAUNCH), {'mvg_ros': REPO}, {**ZED, 'rectify': 'true'})
    remaps = {n['executable']: dict(n['remappings']) for n in nodes}
    for name in ('disparity_node', 'stereo_odometry_node'):
        assert remaps[name] == {'left/image_rect': ZED['left_image'], 'right/image_rect': ZED['right_image'],
                                'left/camera_info': ZED['left_camera_info'],
                                'right/camera_info': ZED['right_camera_info']}
    # the cloud's colours keep stereo_image_proc's name unless given; its calibration: the same camera_infos
    assert remaps['point_cloud_node'] == {'left/image_rect_color': 'left/image_rect_color',
                                          'left/camera_info': ZED['left_camera_info'],
                                          'right/camera_info': ZED['right_camera_info']}
    assert all(n['parameters'][1]['rectify'] == 'true' for n in nodes)
    _, nodes = describe(load(REPO / LAUNCH), {'mvg_ros': REPO},
                        {**ZED, 'left_color_image': '/zed/zed_node/left/image_rect_color'})
    assert dict(nodes[1]['remappings'])['left/image_rect_color'] == '/zed/zed_node/left/image_rect_color'


def test_odometry_launch_starts_the_odometry_node_alone():
    odometry = Path('launch') / 'odometry.launch.py'
    declared, nodes = describe(load(REPO / odometry), {'mvg_ros': REPO}, {**ZED, 'namespace': 'vo'})
    assert [n['executable'] for n in nodes] == ['stereo_odometry_node']
    assert nodes[0]['namespace'] == 'vo'
    assert dict(nodes[0]['remappings'])['left/image_rect'] == ZED['left_image']
    assert nodes[0]['parameters'][0] == REPO / 'config' / 'stereo_odometry_node.yaml'
    assert 'odometry_params_file' in declared


def test_launch_file_refuses_an_undeclared_argument_use(tmp_path):
    bad = tmp_path / LAUNCH
    bad.parent.mkdir()
    bad.write_text(
        'from launch import LaunchDescription\n'
        'from launch.substitutions import LaunchConfiguration\n'
        'from launch_ros.actions import Node\n'
        'def generate_launch_description():\n'
        "    ns = LaunchConfiguration('ns')\n"
        "    return LaunchDescription([Node(package='mvg_ros', executable='x', namespace=ns)])\n"
    )
    with pytest.raises(KeyError, match="'ns' is used but not declared"):
        describe(load(bad), {'mvg_ros': tmp_path})


@pytest.mark.timeout(300)
def test_colcon_build_installs_executables_config_and_launch(tmp_path):
    colcon = Path(sys.executable).parent / 'colcon'
    if not colcon.exists():
        pytest.skip('colcon not installed in this venv (requirements.txt pins colcon-core, colcon-ros)')
    src = tmp_path / 'ws' / 'src' / 'mvg_ros'
    src.mkdir(parents=True)
    ignore = shutil.ignore_patterns('__pycache__', '*.egg-info')
    for name in PACKAGE_FILES:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=ignore)
        else:
            shutil.copy2(path, src / name)
    env = {**os.environ, 'PATH': f'{colcon.parent}{os.pathsep}{os.environ.get("PATH", "")}'}
    env.pop('PYTHONPATH', None)
    done = subprocess.run(
        [str(colcon), 'build', '--event-handlers', 'console_direct-'],
        cwd=tmp_path / 'ws',
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    prefix = tmp_path / 'ws' / 'install' / 'mvg_ros'
    lib = prefix / 'lib' / 'mvg_ros'
    for script in (*NODES, 'stereo_node', 'mvg-ros'):
        assert (lib / script).is_file() and os.access(lib / script, os.X_OK), script
    share = prefix / 'share' / 'mvg_ros'
    assert (share / 'package.xml').read_text() == (REPO / 'package.xml').read_text()
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'mvg_ros').is_file()
    configs = {p.name for p in (share / 'config').iterdir()}
    assert {f'{n}.yaml' for n in NODES} | {'foxglove_layout.json'} <= configs
    assert configs == {p.name for p in (REPO / 'config').iterdir() if p.suffix in ('.yaml', '.json')}
    assert (share / LAUNCH).read_text() == (REPO / LAUNCH).read_text()
    _check_launch(share)
    # the install space holds the package itself (-S: without the venv's site, whose editable-install
    # finder would win over PYTHONPATH; the CLI table needs nothing but the standard library)
    site = next(prefix.glob('lib/python3*/site-packages'))
    probe = 'import mvg_ros.cli, sys; print(mvg_ros.cli.__file__); sys.exit(mvg_ros.cli.main(["--help"]))'
    done = subprocess.run(
        [sys.executable, '-S', '-c', probe],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
        env={**env, 'PYTHONPATH': str(site)},
    )
    assert done.returncode == 0 and 'view' in done.stdout, done.stderr
    assert Path(done.stdout.splitlines()[0]).is_relative_to(site)


#: import name -> rosdep key (keys other than *-pip were checked in rosdistro's rosdep/python.yaml)
IMPORT_KEYS = {
    'rclpy': 'rclpy',
    'rcl_interfaces': 'rcl_interfaces',
    'builtin_interfaces': 'builtin_interfaces',
    'sensor_msgs': 'sensor_msgs',
    'stereo_msgs': 'stereo_msgs',
    'geometry_msgs': 'geometry_msgs',
    'nav_msgs': 'nav_msgs',
    'std_msgs': 'std_msgs',
    'diagnostic_msgs': 'diagnostic_msgs',
    'rosgraph_msgs': 'rosgraph_msgs',
    'numpy': 'python3-numpy',
    'cv2': 'python3-opencv',
    'yaml': 'python3-yaml',
    'matplotlib': 'python3-matplotlib',
    'tqdm': 'python3-tqdm',
    'gtsam': 'gtsam',
    'gtsam_unstable': 'gtsam',
    'rosbags': 'python3-rosbags-pip',
    'rerun': 'python3-rerun-sdk-pip',
    'foxglove': 'python3-foxglove-sdk-pip',
}


def test_package_xml_declares_every_mapped_import_and_defines_its_pip_keys():
    import ast
    import xml.etree.ElementTree as ET

    root = ET.parse(REPO / 'package.xml').getroot()
    declared = {e.text for e in root.findall('exec_depend')}
    imported = set()
    for path in (REPO / 'mvg_ros').rglob('*.py'):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported |= {a.name.split('.')[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                imported.add(node.module.split('.')[0])
    needed = {IMPORT_KEYS[name] for name in imported if name in IMPORT_KEYS}
    assert needed <= declared, f'undeclared rosdep keys: {sorted(needed - declared)}'
    custom = yaml.safe_load((REPO / 'rosdep.yaml').read_text())
    pip_keys = {
        e.text for e in root.findall('exec_depend') + root.findall('test_depend') if e.text.endswith('-pip')
    }
    assert pip_keys == set(custom)
    for key, rule in custom.items():
        assert rule['ubuntu']['pip']['packages'], key
