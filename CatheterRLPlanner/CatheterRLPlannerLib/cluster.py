"""Ray, for the work that outgrows one process: leave-one-out folds, evaluations, GA3C's agents.

Ray is an optional dependency (``pip install -e '.[cluster]'``). :func:`connect` starts a local
instance on the cores this process may use, or joins a running cluster by its address (``auto``
for the one ``ray start`` made on this machine, ``HOST:PORT``, or ``ray://HOST:PORT`` for Ray
Client). The work sent to Ray is plain functions and classes of this library, made remote at the
call site (:func:`remote`), so nothing here depends on Ray at import time.

Every node must have this package installed (the same version), since tasks and actors import it.
Results come back to the driver through Ray's object store, so no shared filesystem is needed for
them; the files a task reads (cohort cache, models) come from the node it runs on.
"""

from __future__ import annotations

import logging

from .errors import CatheterPlannerError, PlannerInputError
from .threads import available_cores

LOCAL = "local"            # the address for "start a local instance", as ``--ray`` without a value
CONNECT_TIMEOUT_S = 5.0


def ray_module():
    """The ``ray`` module, or a clear error naming the extra to install."""
    try:
        import ray
    except ImportError:
        raise PlannerInputError("Ray is not installed; install the cluster extra: pip install -e '.[cluster]'") from None
    return ray


def connect(address: str | None = LOCAL) -> dict:
    """Start a local Ray instance (``address`` None or ``local``) or join the cluster at ``address``;
    a process that is already connected stays so. Returns ``{"address", "cpus", "nodes"}``."""
    ray = ray_module()
    if not ray.is_initialized():
        options = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING}
        try:
            if address in (None, "", LOCAL):
                ray.init(num_cpus=available_cores(), **options)
            else:
                _check_reachable(address)
                ray.init(address=address, **options)
        except PlannerInputError:
            raise
        except (ConnectionError, ValueError, RuntimeError, TimeoutError) as error:
            first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
            raise PlannerInputError(f"cannot connect to the Ray cluster at '{address}' ({first[:200]}); start one "
                                    "with 'ray start --head' or leave the address out for a local instance") from None
    resources = ray.cluster_resources()
    return {"address": address or LOCAL, "cpus": float(resources.get("CPU", 0.0)), "nodes": len(ray.nodes())}


def _check_reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Refuse a HOST:PORT (or ray://HOST:PORT) nobody listens on at once: Ray itself retries for minutes."""
    import socket

    if address == "auto":
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise PlannerInputError(f"a Ray address is 'auto', HOST:PORT or ray://HOST:PORT, got '{address}'")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as error:
        raise PlannerInputError(f"no Ray cluster answers at '{address}' ({error.strerror or error}); start one with "
                                "'ray start --head' or leave the address out for a local instance") from None


def remote(function_or_class, **options):
    """``ray.remote`` with ``options`` (``num_cpus``, ``max_retries``, ...), applied at the call site."""
    return ray_module().remote(**options)(function_or_class) if options else ray_module().remote(function_or_class)


def gather_in_order(refs: list, on_done=None) -> list:
    """The results of ``refs`` in their order, calling ``on_done(index, result)`` as each finishes
    (in finishing order), so that progress shows while the slower ones run. A task's error of this
    library is raised as the task raised it (its message, without Ray's remote traceback)."""
    ray = ray_module()
    results: list = [None] * len(refs)
    index_of = {ref: index for index, ref in enumerate(refs)}
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        for ref in done:
            result = get(ref)
            results[index_of[ref]] = result
            if on_done is not None:
                on_done(index_of[ref], result)
    return results


def get(ref, timeout_s: float | None = None):
    """``ray.get``, raising a task's own :class:`CatheterPlannerError` (not Ray's wrapper, whose text
    carries the remote traceback)."""
    ray = ray_module()
    try:
        return ray.get(ref, timeout=timeout_s)
    except ray.exceptions.RayTaskError as error:
        cause = getattr(error, "cause", None)
        if isinstance(cause, CatheterPlannerError):
            raise cause from None
        raise
