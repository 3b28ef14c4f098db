"""Find what a parameter file or a remapping names but no node of the graph uses.

rclpy applies a ``--params-file`` entry only to nodes whose fully qualified name matches its key
(``/**``, ``/**/disparity_node``, ``/stereo/disparity_node``; a key without a leading ``/`` gets
one, as rcl does) and only for parameters a node declares; a ``--remap`` only to names that some
node uses. Anything else is silently ignored by ROS. :func:`graph_warnings` lists each such entry
in one line naming it, so `mvg-ros run` / `up` can show it (a misspelt ``disparity_rnage``, a key
``/**/disparty_node``, a key for ``disparity_node`` while ``stereo_node`` runs).
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from mvg_ros.suggest import did_you_mean

__all__ = ['params_entries', 'key_matches', 'graph_warnings', 'NodeFacts']

_SKIP_REMAP = ('__ns', '__node', '__name', '__log_level', '__log_config_file')


def _flatten(prefix: str, value: Any) -> Iterator[str]:
    if isinstance(value, Mapping):
        for key, sub in value.items():
            yield from _flatten(f'{prefix}.{key}' if prefix else str(key), sub)
    else:
        yield prefix


def params_entries(path: str | Path) -> dict[str, list[str]]:
    """Node key -> parameter names (nested mappings joined with '.') of a ROS 2 parameter file."""
    import yaml

    content = yaml.safe_load(Path(path).read_text()) or {}
    out: dict[str, list[str]] = {}
    for key, body in content.items() if isinstance(content, Mapping) else ():
        params = body.get('ros__parameters', {}) if isinstance(body, Mapping) else {}
        out[str(key)] = list(_flatten('', params)) if isinstance(params, Mapping) else []
    return out


def key_matches(key: str, fqn: str) -> bool:
    """True if the parameter-file node key ``key`` applies to the node named ``fqn`` (rcl rules)."""
    name = key if key.startswith('/') else f'/{key}'
    pattern = ''
    for part in re.split(r'(/\*\*|/\*)', name):
        if part == '/**':
            pattern += r'(/[^/]+)*'
        elif part == '/*':
            pattern += r'/[^/]+'
        else:
            pattern += re.escape(part)
    return re.fullmatch(pattern, fqn) is not None


@dataclasses.dataclass(frozen=True)
class NodeFacts:
    """What :func:`graph_warnings` reads of a node; plain data, so a node in another process can send it."""

    name: str
    namespace: str
    fqn: str
    declared: frozenset[str]  # parameter names
    published: frozenset[str]  # topics, resolved
    subscribed: frozenset[str]  # topics, resolved
    services: frozenset[str]  # served and called, resolved

    @property
    def topics(self) -> frozenset[str]:
        """Every topic the node publishes or subscribes to."""
        return self.published | self.subscribed

    @classmethod
    def of(cls, node: Any) -> NodeFacts:
        """The facts of an rclpy node (or facts already)."""
        if isinstance(node, NodeFacts):
            return node
        return cls(
            node.get_name(),
            node.get_namespace(),
            node.get_fully_qualified_name(),
            frozenset(node.get_parameters_by_prefix('').keys()),
            frozenset(p.topic_name for p in node.publishers),
            frozenset(s.topic_name for s in node.subscriptions),
            frozenset({s.srv_name for s in node.services} | {c.srv_name for c in node.clients}),
        )

    def to_json(self) -> dict[str, Any]:
        """A JSON-able dict (:meth:`from_json` reads it back)."""
        return {k: sorted(v) if isinstance(v, frozenset) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> NodeFacts:
        """The facts :meth:`to_json` wrote."""
        return cls(**{k: frozenset(v) if isinstance(v, list) else v for k, v in data.items()})


def _params_warnings(path: str | Path, nodes: Sequence[NodeFacts]) -> list[str]:
    warnings = []
    names = [n.fqn for n in nodes]
    for key, params in params_entries(path).items():
        matched = [n for n in nodes if key_matches(key, n.fqn)]
        if not matched:
            shown = ', '.join(params[:4]) + (', ...' if len(params) > 4 else '')
            warnings.append(
                f'--params {path}: key {key!r} matches no node of this graph ({", ".join(names)}): '
                f'its {len(params)} parameter(s) ({shown}) are not applied'
            )
            continue
        declared: set[str] = set().union(*(n.declared for n in matched))
        for param in params:
            if param in declared:
                continue
            hint = did_you_mean(param, declared)
            who = ', '.join(n.fqn for n in matched)
            warnings.append(
                f'--params {path}: parameter {param!r} under {key!r} is declared by no matched node '
                f'({who}): not applied{hint}'
            )
    return warnings


def _resolve(name: str, namespace: str) -> str:
    if name.startswith('/'):
        return name
    return f'{namespace.rstrip("/")}/{name}' if namespace.strip('/') else f'/{name}'


def _remap_warnings(remaps: Iterable[str], nodes: Sequence[NodeFacts]) -> list[str]:
    warnings = []
    for remap in remaps:
        rule, _, to = remap.partition(':=')
        node_name, _, source = rule.rpartition(':')
        if source.startswith(_SKIP_REMAP) or '~' in remap or '{' in remap:
            continue
        targets = [n for n in nodes if not node_name or n.name == node_name]
        if not targets:
            warnings.append(
                f'--remap {remap}: names node {node_name!r}, which is not in this graph '
                f'({", ".join(n.name for n in nodes)}): not applied'
            )
            continue
        if not any(_resolve(to, node.namespace) in node.topics | node.services for node in targets):
            warnings.append(
                f'--remap {remap}: no topic of {"node " + node_name if node_name else "the nodes"} is '
                f'named {to!r} after remapping: {source!r} is a name no node uses'
            )
    return warnings


def graph_warnings(
    nodes: Sequence[Any], params_file: str | Path | None = None, remaps: Iterable[str] = ()
) -> list[str]:
    """One line per params-file key, parameter or remap that no node of ``nodes`` uses.

    ``nodes``: rclpy nodes or their :class:`NodeFacts` (those of nodes in several processes).
    """
    facts = [NodeFacts.of(n) for n in nodes]
    warnings = _params_warnings(params_file, facts) if params_file is not None else []
    return warnings + _remap_warnings(remaps, facts)
