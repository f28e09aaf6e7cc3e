"""Where the network of a benchmark or launch comes from: a generator or a file.

:func:`load_network_source` is what ``paracoord bench water`` and ``paracoord launch
water`` call for ``--network NAME [--scale K]`` and ``--network-file FILE``;
:func:`partition_network` picks the partition that suits the network (tank groups
for the generated networks, a graph partition for imported ones).
"""

from __future__ import annotations

import stat
from pathlib import Path

from plants.water.fileformat import load_network
from plants.water.generators import (
    barcelona_network,
    dwn3_network,
    medium_network,
    scaled_network,
)
from plants.water.network import Network, NetworkError
from plants.water.partition import Partition, auto_partition

#: Names of the generated networks.
GENERATED_NETWORKS = ("dwn3", "medium", "barcelona")


def input_file_problem(path: str | Path) -> str | None:
    """Why ``path`` cannot be read as a network file, or ``None`` if it can be opened.

    Parameters
    ----------
    path : str or Path
        A ``paracoord-water/1`` or EPANET file named on the command line.

    Returns
    -------
    str or None
        ``"no such file"``, ``"is a directory, not a file"``, ``"not a regular file"``
        (a device or a pipe, e.g. ``/dev/null``) or ``"the file is empty"``; ``None``
        for a non-empty regular file.
    """
    try:
        st = Path(path).stat()
    except FileNotFoundError:
        return "no such file"
    except OSError as exc:  # permission denied on a parent, a too-long name, ...
        return f"cannot read it: {exc.strerror or exc}"
    if stat.S_ISDIR(st.st_mode):
        return "is a directory, not a file"
    if not stat.S_ISREG(st.st_mode):
        # /dev/null, a FIFO: reading would give nothing (or block), not a network
        return "not a regular file"
    if st.st_size == 0:
        return "the file is empty"
    return None


def load_network_source(
    network: str | None,
    network_file: str | Path | None,
    scale: int | None = None,
    seed: int = 0,
) -> Network:
    """The network named by the command-line flags.

    Parameters
    ----------
    network : str or None
        ``dwn3``, ``medium`` or ``barcelona`` (ignored when ``network_file`` is given,
        so that a command's default ``--network`` does not get in the way).
    network_file : str or Path or None
        A ``paracoord-water/1`` file (``.json``), or an EPANET file (``.inp``, imported
        with the defaults of :class:`plants.water.epanet.ImportOptions`; use
        ``paracoord water import`` to choose other settings and see the report).
    scale : int or None
        Generated networks only: ``k`` gives ``scaled_network(k, seed)`` (``k``
        Barcelona-size copies); ``None`` gives ``network`` itself.
    seed : int
        Generator seed (generated networks only).

    Returns
    -------
    Network
        Validated.

    Raises
    ------
    NetworkError
        (a ``ValueError``) Unknown name, missing or invalid file, ``scale`` with a file,
        or neither a name nor a file; the message names the flag or the element.
    """
    if network_file is not None:
        if scale is not None and scale != 1:
            raise NetworkError("--scale applies to generated networks, not to --network-file")
        path = Path(network_file)
        problem = input_file_problem(path)
        if problem is not None:
            raise NetworkError(f"--network-file {str(path)!r}: {problem}")
        if path.suffix.lower() == ".inp":
            from plants.water.epanet import import_inp

            net, _report = import_inp(path)
            return net
        try:
            return load_network(path)
        except OSError as exc:
            raise NetworkError(f"--network-file {str(path)!r}: {exc}") from exc
    if scale is not None:
        if scale < 1:
            raise NetworkError(f"--scale must be >= 1, got {scale}")
        return scaled_network(scale, seed=seed)
    if network is None:
        raise NetworkError("give a network name (--network) or a file (--network-file)")
    if network == "dwn3":
        return dwn3_network()
    if network == "medium":
        return medium_network(seed)
    if network == "barcelona":
        return barcelona_network(seed)
    raise NetworkError(
        f"unknown network {network!r}; choose one of {', '.join(GENERATED_NETWORKS)} "
        "or give --network-file"
    )


def partition_network(net: Network, n_groups: int) -> Partition:
    """Tank groups for generated networks, a graph partition for imported ones.

    A network with pipes (``kind="pipe"``, i.e. imported from EPANET) is cut by
    :func:`plants.water.graph_partition.graph_partition` (METIS when installed), which
    also serves more groups than tanks; every other network keeps
    :func:`plants.water.partition.auto_partition`, as before.

    Parameters
    ----------
    net : Network
        The network.
    n_groups : int
        Number of groups (local MPC agents).

    Returns
    -------
    Partition
    """
    if any(a.kind == "pipe" for a in net.actuators):
        from plants.water.graph_partition import graph_partition

        return graph_partition(net, n_groups)
    return auto_partition(net, n_groups)
