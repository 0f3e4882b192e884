"""Reading YAML that came from a file (a run folder's ``config.yaml``, an avatar file's stored
config) with its expanded size bounded.

``yaml.safe_load`` runs no code, but it resolves aliases to shared objects, so ten lines of
anchors can stand for 10^9 values: a later ``json.dumps`` (the config hash) or a deep copy
expands them until memory runs out. The node graph is composed first and its size counted
as if every alias were written out; only a graph within ``MAX_NODES`` is constructed.
"""

from __future__ import annotations

from typing import Any

import yaml

from avatarkit.errors import AvatarkitError

MAX_CHARS = 16 << 20  # a resolved run config is a few kB
MAX_NODES = 1_000_000  # and a few hundred nodes; aliases counted as often as they are used


def load(text: str, where: str) -> Any:
    """The document ``text`` holds, as plain Python values.

    Args:
        text: the YAML text.
        where: what it is, for messages (a path, or a path and key).

    Raises:
        yaml.YAMLError: the text is not valid YAML (callers name the line).
        AvatarkitError: the text, its nesting or what its aliases expand to is past the
            bounds, or an alias refers to a node that holds it.
    """
    if len(text) > MAX_CHARS:
        raise AvatarkitError(f"{where}: {len(text):,} characters, more than the {MAX_CHARS:,} a run config may hold")
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        if _expanded_size(node, {}, set(), where) > MAX_NODES:
            raise AvatarkitError(f"{where}: its aliases expand to more than {MAX_NODES:,} YAML nodes "
                                 "(a resolved run config has a few hundred)")  # fmt: skip
        return loader.construct_document(node)
    except RecursionError:  # PyYAML composes and constructs nested nodes recursively
        raise AvatarkitError(f"{where}: nested deeper than Python's recursion limit "
                             "(a run config is a few levels deep)") from None
    finally:
        loader.dispose()


def _expanded_size(node: yaml.Node, sizes: dict[int, int], open_nodes: set[int], where: str) -> int:
    """Nodes below and including ``node``, each alias counted in full (memoised per node)."""
    key = id(node)
    if key in sizes:
        return sizes[key]
    if key in open_nodes:
        raise AvatarkitError(f"{where}: an alias refers to a node that holds it (a recursive structure); "
                             "a run config is a tree")  # fmt: skip
    open_nodes.add(key)
    total = 1
    if isinstance(node, yaml.SequenceNode):
        children = node.value
    elif isinstance(node, yaml.MappingNode):
        children = [n for pair in node.value for n in pair]
    else:
        children = []
    for child in children:
        total += _expanded_size(child, sizes, open_nodes, where)
        if total > MAX_NODES:  # stop counting: the figure is only reported as past the bound
            break
    open_nodes.discard(key)
    sizes[key] = total
    return total
