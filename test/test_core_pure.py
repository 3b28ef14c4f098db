"""mvg_ros.core stays pure: every module imports with rclpy and rosbags absent."""

import pkgutil
import subprocess
import sys
from pathlib import Path

import mvg_ros.core

CORE_MODULES = sorted(f'mvg_ros.core.{m.name}' for m in pkgutil.iter_modules(mvg_ros.core.__path__))

PROBE = """
import sys
sys.modules['rclpy'] = None     # any 'import rclpy' now raises ImportError
sys.modules['rosbags'] = None
import importlib
for name in sys.argv[1:]:
    importlib.import_module(name)
ros = ('rclpy', 'rosbags', 'sensor_msgs', 'rosidl_runtime_py')
leaked = sorted(m for m in sys.modules if m.split('.')[0] in ros and sys.modules[m] is not None)
print('LEAKED', leaked)
"""


def test_core_modules_listed():
    assert 'mvg_ros.core.camera' in CORE_MODULES


def test_core_imports_without_rclpy():
    proc = subprocess.run(
        [sys.executable, '-c', PROBE, *CORE_MODULES],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == 'LEAKED []', proc.stdout
