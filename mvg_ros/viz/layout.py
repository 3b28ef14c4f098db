"""The Foxglove layout `config/foxglove_layout.json` (Layouts > Import from file, Foxglove or Lichtblick).

Written in the classic layout format both apps import (``configById`` + the ``layout`` mosaic
tree + ``globalVariables`` / ``userNodes`` / ``playbackConfig``); each panel's config is built
with foxglove-sdk's typed layout classes (``foxglove.layouts``), so its keys are the ones the
panels read. Regenerate: ``python -m mvg_ros.viz.layout config/foxglove_layout.json``
(``test/test_layout.py`` fails when the file and this module disagree).

Panels (topics in the default namespace ``/stereo``):

- left column: the left image, ``disparity/image`` (the colourised disparity), and
  ``features/image`` (the odometry's tracks);
- right, top: a 3D panel in the ``odom`` frame with ``points2`` (rgb), ``odom`` and ``path``,
  ``odom_optimized``, and the ground truth: ``/ground_truth/odom`` and its TF frame
  ``stereo_left_optical_gt`` (see :mod:`mvg_ros.bag.frames`);
- right, bottom: a plot of the nodes' processing times from ``/diagnostics``
  (``last_processing_ms`` of the disparity and point-cloud nodes, ``total_ms`` and
  ``backend_update_ms`` of the odometry node).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from mvg_ros.topics import GT_ODOM, LEFT_FRAME, LEFT_IMAGE_RECT, NAMESPACE, ODOM_FRAME

__all__ = ['layout', 'layout_text', 'LAYOUT_PATH', 'PLOTTED', 'main']

LAYOUT_PATH = Path('config') / 'foxglove_layout.json'
#: (node name, diagnostics key) plotted, in order
PLOTTED = (
    ('disparity_node', 'last_processing_ms'),
    ('point_cloud_node', 'last_processing_ms'),
    ('stereo_odometry_node', 'total_ms'),
    ('stereo_odometry_node', 'backend_update_ms'),
)


def _config(panel: Any) -> dict[str, Any]:
    import foxglove.layouts as fl

    content = json.loads(fl.Layout(content=panel).to_json())['content']
    return dict(content['config'])


def _image(topic: str) -> dict[str, Any]:
    import foxglove.layouts as fl

    return _config(fl.ImagePanel(config=fl.ImageConfig(image_mode=fl.ImageModeConfig(image_topic=topic))))


def layout(namespace: str = NAMESPACE) -> dict[str, Any]:
    """The layout as a dict (classic Foxglove / Lichtblick import format)."""
    import foxglove.layouts as fl

    ns = namespace.rstrip('/')
    three_d = fl.ThreeDeePanel(
        config=fl.ThreeDeeConfig(
            follow_tf=ODOM_FRAME,
            follow_mode='follow-none',
            topics={
                f'{ns}/points2': fl.BaseRendererPointCloudTopicSettings(
                    visible=True, point_size=2.0, color_mode='rgb', color_field='rgb'
                ),
                f'{ns}/odom': fl.BaseRendererPoseTopicSettings(visible=True, type='arrow', color='#2f80ed'),
                f'{ns}/path': fl.BaseRendererPosesTopicSettings(
                    visible=True, type='line', gradient=('#2f80ed', '#2f80ed')
                ),
                f'{ns}/odom_optimized': fl.BaseRendererPoseTopicSettings(
                    visible=True, type='arrow', color='#27ae60'
                ),
                f'{ns}/path_optimized': fl.BaseRendererPosesTopicSettings(
                    visible=True, type='line', gradient=('#27ae60', '#27ae60')
                ),
                GT_ODOM: fl.BaseRendererPoseTopicSettings(visible=True, type='arrow', color='#eb5757'),
            },
            transforms={
                f'frame:{LEFT_FRAME}_gt': fl.BaseRendererLayerSettingsTransform(visible=True),
                f'frame:{LEFT_FRAME}': fl.BaseRendererLayerSettingsTransform(visible=True),
            },
        )
    )
    plot = fl.PlotPanel(
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(
                    value=f'/diagnostics.status[:]{{name=="{ns}/{node}"}}.values[:]{{key=="{key}"}}.value',
                    label=f'{node} {key}',
                    timestamp_method='receiveTime',
                )
                for node, key in PLOTTED
            ],
            y_axis_label='ms',
            show_legend=True,
        )
    )
    panels = {
        'Image!left': _image(LEFT_IMAGE_RECT.replace(NAMESPACE, ns, 1)),
        'Image!disparity': _image(f'{ns}/disparity/image'),
        'Image!features': _image(f'{ns}/features/image'),
        '3D!scene': _config(three_d),
        'Plot!processing': _config(plot),
    }
    mosaic = {
        'direction': 'row',
        'splitPercentage': 38,
        'first': {
            'direction': 'column',
            'first': 'Image!left',
            'second': {'direction': 'column', 'first': 'Image!disparity', 'second': 'Image!features'},
            'splitPercentage': 34,
        },
        'second': {
            'direction': 'column',
            'first': '3D!scene',
            'second': 'Plot!processing',
            'splitPercentage': 68,
        },
    }
    return {
        'configById': panels,
        'globalVariables': {},
        'userNodes': {},
        'playbackConfig': {'speed': 1},
        'layout': mosaic,
    }


def layout_text(namespace: str = NAMESPACE) -> str:
    """The layout file's text (indented JSON, trailing newline)."""
    return json.dumps(layout(namespace), indent=2, sort_keys=True) + '\n'


def main(argv: list[str] | None = None) -> int:
    """``python -m mvg_ros.viz.layout [PATH] [--namespace NS]``: write the layout file."""
    args = list(sys.argv[1:] if argv is None else argv)
    namespace = NAMESPACE
    if '--namespace' in args:
        i = args.index('--namespace')
        namespace = args[i + 1]
        del args[i : i + 2]
    path = Path(args[0]) if args else LAYOUT_PATH
    path.write_text(layout_text(namespace))
    print(f'wrote {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
