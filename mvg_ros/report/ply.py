"""PLY point-cloud files: write xyz (+ rgb) as binary little-endian or ASCII, read them back.

Coordinates are written as float32 in the cloud's own frame and unit (metres for mvg_ros clouds);
colours as uchar red/green/blue. Points with any non-finite coordinate are dropped on write.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mvg_ros.errors import MvgError

__all__ = ['write_ply', 'read_ply']

_XYZ_DTYPE = [('x', '<f4'), ('y', '<f4'), ('z', '<f4')]
_RGB_DTYPE = [('red', 'u1'), ('green', 'u1'), ('blue', 'u1')]


def write_ply(path: str | Path, xyz: np.ndarray, rgb: np.ndarray | None = None, binary: bool = True) -> int:
    """Write finite points of xyz ((N,3) or (H,W,3), metres) with optional rgb uint8; return the count.

    The file is written beside its target and renamed into place, so a failed write never leaves
    a truncated PLY behind.
    """
    path = Path(path)
    pts = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    keep = np.isfinite(pts).all(axis=1)
    pts = pts[keep]
    colours = None
    if rgb is not None:
        colours = np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)
        if colours.shape[0] != keep.shape[0]:
            raise MvgError(f'{path}: rgb has {colours.shape[0]} points, xyz has {keep.shape[0]}')
        colours = colours[keep]
    dtype = _XYZ_DTYPE + (_RGB_DTYPE if colours is not None else [])
    rows = np.empty(pts.shape[0], dtype=dtype)
    rows['x'], rows['y'], rows['z'] = pts[:, 0], pts[:, 1], pts[:, 2]
    if colours is not None:
        rows['red'], rows['green'], rows['blue'] = colours[:, 0], colours[:, 1], colours[:, 2]
    props = ['property float x', 'property float y', 'property float z']
    if colours is not None:
        props += ['property uchar red', 'property uchar green', 'property uchar blue']
    fmt = 'binary_little_endian' if binary else 'ascii'
    lines = ['ply', f'format {fmt} 1.0', f'element vertex {pts.shape[0]}', *props, 'end_header']
    header = '\n'.join(lines) + '\n'
    tmp = path.with_name(path.name + '.part')
    try:
        with open(tmp, 'wb') as f:
            f.write(header.encode('ascii'))
            if binary:
                f.write(rows.tobytes())
            else:
                cols = [rows[name] for name in rows.dtype.names or ()]
                for i in range(rows.shape[0]):
                    line = ' '.join(f'{c[i]:.7g}' if c.dtype.kind == 'f' else str(c[i]) for c in cols)
                    f.write((line + '\n').encode('ascii'))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return int(pts.shape[0])


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a PLY written by :func:`write_ply` (vertex x,y,z float + optional uchar rgb).

    Returns (xyz float32 (N,3), rgb uint8 (N,3) or None). Raises MvgError naming the file for
    any other layout.
    """
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b'end_header\n')
    if not data.startswith(b'ply\n') or end < 0:
        raise MvgError(f'{path}: not a PLY file (no "ply" / "end_header" lines)')
    lines = data[:end].decode('ascii').splitlines()
    fmt = next((ln.split()[1] for ln in lines if ln.startswith('format ')), '')
    count = next((int(ln.split()[2]) for ln in lines if ln.startswith('element vertex ')), -1)
    props = [ln.split() for ln in lines if ln.startswith('property ')]
    names = [p[-1] for p in props]
    if count < 0 or names[:3] != ['x', 'y', 'z'] or fmt not in ('binary_little_endian', 'ascii'):
        raise MvgError(f'{path}: unsupported PLY layout (format {fmt!r}, properties {names})')
    type_map = {'float': '<f4', 'float32': '<f4', 'double': '<f8', 'uchar': 'u1', 'uint8': 'u1'}
    try:
        dtype = np.dtype([(p[-1], type_map[p[1]]) for p in props])
    except KeyError as exc:
        raise MvgError(f'{path}: unsupported PLY property type {exc.args[0]!r}') from exc
    body = data[end + len(b'end_header\n') :]
    if fmt == 'binary_little_endian':
        if len(body) < count * dtype.itemsize:
            raise MvgError(
                f'{path}: truncated, {len(body)} bytes for {count} vertices of {dtype.itemsize} bytes'
            )
        rows = np.frombuffer(body, dtype=dtype, count=count)
    else:
        table = np.loadtxt(body.decode('ascii').splitlines(), ndmin=2) if count else np.zeros((0, len(names)))
        if table.shape[0] != count:
            raise MvgError(f'{path}: header says {count} vertices, body has {table.shape[0]}')
        rows = np.empty(count, dtype=dtype)
        for i, name in enumerate(names):
            rows[name] = table[:, i]
    xyz = np.stack([rows['x'], rows['y'], rows['z']], axis=1).astype(np.float32)
    rgb = None
    if {'red', 'green', 'blue'} <= set(names):
        rgb = np.stack([rows['red'], rows['green'], rows['blue']], axis=1).astype(np.uint8)
    return xyz, rgb
