"""config/<node>.yaml are what mvg_ros.ros.configs writes (regenerate: python -m mvg_ros.ros.configs)."""

from pathlib import Path

import pytest

from mvg_ros.ros.configs import NODE_MODULES, config_text

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize('module', NODE_MODULES, ids=lambda m: m.NODE_NAME)
def test_config_file_is_generated(module):
    path = REPO / 'config' / f'{module.NODE_NAME}.yaml'
    expected = config_text(module.NODE_NAME, module.PARAM_CLASSES, getattr(module, 'PARAM_PREFIXES', ()))
    assert path.read_text() == expected, f'{path.name} is stale: run python -m mvg_ros.ros.configs'


def test_node_modules_do_not_import_the_config_writer():
    for module in NODE_MODULES:
        assert 'configs' not in Path(module.__file__).read_text()
