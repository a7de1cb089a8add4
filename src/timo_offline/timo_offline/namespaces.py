"""Which twin of a bag to read: the namespaces a bag's twin topics are in (no ROS import).

A bag may hold one twin under any namespace (``/arm7/boundary_state``) or several side by
side.  :func:`twin_namespaces` lists the namespaces that hold any of the given relative topics
(from the bag's summary: no message is read); :func:`chosen_namespace` picks the one to read:
the one asked for (it must be there), else the bag's only one, else none (two or more: the
choice is not obvious, :class:`NamespaceError`).  ``timo calibrate`` says which it used.
"""
from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path


class NamespaceError(ValueError):
    """A namespace that the bag does not hold, or a bag whose twin is not obvious: one line,
    exit status 2."""

    exit_code = 2


def twin_namespaces(path: str | Path, topics: Iterable[str]) -> dict[str, tuple[str, ...]]:
    """Namespace (``'/'`` or ``'/arm7'``) → the relative topics of ``topics`` it holds with at
    least one message, in the order of the bag's channels.

    :raises timo_recorder.bag_reader.BagError: a bag that is not there or not whole (exit 1).
    """
    from timo_recorder.bag_reader import open_bag

    wanted = {t.rsplit('/', 1)[-1] for t in topics}
    found: dict[str, list[str]] = {}
    with open_bag(path) as bag:
        for name, info in bag.topics.items():
            parent, _, relative = name.rpartition('/')
            if relative in wanted and info.count > 0:
                found.setdefault(parent or '/', []).append(relative)
    return {ns: tuple(names) for ns, names in found.items()}


def chosen_namespace(path: str | Path, namespace: str | None, topics: Iterable[str]
                     ) -> tuple[str, str]:
    """(namespace, why) of the twin to read in the bag at ``path``: ``namespace`` when given
    (it must hold one of ``topics``), else the bag's only namespace holding them.

    :param namespace: an absolute namespace (``'/arm2'``) or None.
    :param topics: the relative topics that make a twin for the reader (e.g.
        ``boundary_state``, ``command``, ``applied_command``).
    :raises NamespaceError: the namespace asked for is not in the bag, or the bag holds two
        or more and none was asked for.
    """
    topics = tuple(topics)
    found = twin_namespaces(path, topics)
    listed = ', '.join(found) or 'none'
    if namespace is not None:
        namespace = '/' + namespace.strip('/') if namespace.strip('/') else '/'
        if namespace not in found:
            raise NamespaceError(f'{path}: has no twin in {namespace} (no '
                                 f'{" or ".join(topics)} there; its namespaces: {listed}): '
                                 'give one of them with --namespace')
        return namespace, 'as --namespace asked'
    if len(found) == 1:
        return next(iter(found)), "the bag's only namespace"
    if not found:
        return '/', 'the bag holds none of ' + ', '.join(topics)
    raise NamespaceError(f'{path}: holds {len(found)} twins ({listed}): choose one with '
                         '--namespace')
