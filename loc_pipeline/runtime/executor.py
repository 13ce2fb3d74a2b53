"""Where extraction and matching run: in this process (``local``, the default) or as Ray tasks (``ray``).

With ``executor.name: ray`` a stage cuts its remaining work into chunks (``chunk_images`` images,
``chunk_pairs`` pairs) and submits one Ray task per chunk. Each task adds its items to the stage's output
through the project's crash-safe writer, as part files of its own (``OUT.h5.parts/part-ray-KEY-*.h5``), and
the driver merges the parts into ``OUT.h5`` when every task is done: the file holds the same datasets as a
local run. A task whose worker dies is retried by Ray (``max_retries``) and skips the items its earlier try
already flushed; a rerun after a crash of the driver skips every finished part, as a local run does.

Every node must see the image and output folders at the same paths (a shared filesystem) and have this
package installed. Without ``address`` the driver starts a one-machine cluster on 127.0.0.1 (no dashboard)
and shuts it down at the end; with one (``auto`` or ``HOST:PORT``) it joins a cluster started with
``ray start --head``. Ray is an optional extra: ``pip install -e ".[ray]"``.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Callable, Iterator, Sequence

from .cli import configure_process
from .progress import tqdm

from matchers.base import UserError

from ..formats.h5store import H5Writer

logger = logging.getLogger("loc_pipeline")

DEFAULT_CONF = {
    "name": "local",
    "address": None,
    "local_cpus": None,
    "chunk_images": 32,
    "chunk_pairs": 128,
    "num_cpus": 1,
    "num_gpus": 0.0,
    "threads": None,
    "max_retries": 3,
}
"""``address``: a running cluster (``auto``, ``HOST:PORT``) or None to start one on this machine with
``local_cpus`` CPUs (None: all). Each task asks for ``num_cpus`` CPUs and ``num_gpus`` GPUs (> 0 runs it on
CUDA) and runs torch on ``threads`` threads (None: ``num_cpus``)."""


class ExecutorError(UserError, RuntimeError):
    """Ray asked for but not installed, or a cluster that cannot be reached."""


def add_arguments(parser) -> None:
    """The ``--executor`` and ``--ray-address`` options of the localize and reconstruct CLIs."""
    parser.add_argument("--executor", choices=("local", "ray"),
                        help="where extraction and matching run (default: the config's executor.name, 'local'); "
                             "'ray' runs chunks of them as Ray tasks and writes the same files (docs/usage.md)")
    parser.add_argument("--ray-address", help="join this Ray cluster ('auto' or HOST:PORT) instead of starting "
                                              "one on this machine; needs --executor ray")


def apply_arguments(conf: dict, args) -> None:
    """``--executor`` / ``--ray-address`` into the config's ``executor`` section."""
    from matchers.base import ConfigError
    if args.executor:
        conf["executor"]["name"] = args.executor
    if args.ray_address:
        if conf["executor"]["name"] != "ray":
            raise ConfigError("--ray-address needs --executor ray (or executor.name: ray in the config)")
        conf["executor"]["address"] = args.ray_address


def _ray():
    try:
        import ray
    except ImportError as err:
        raise ExecutorError("config key 'executor.name' is 'ray' but Ray is not installed: "
                            "pip install -e \".[ray]\" (or use --executor local)") from err
    return ray


@contextlib.contextmanager
def session(conf: dict) -> Iterator[None]:
    """Ray connected for the duration of the block (a no-op for the local executor or when already connected).

    A cluster started here listens on 127.0.0.1 only: Ray binds to the loopback address when its cluster mode
    is off (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, read when Ray is first imported; if Ray was imported
    before, the flag it derived is switched off for the start).
    """
    if conf["name"] != "ray":
        yield
        return
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if not conf["address"]:
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    ray = _ray()
    if ray.is_initialized():
        yield
        return
    try:
        if conf["address"]:
            ray.init(address=conf["address"], log_to_driver=False)
        else:
            with _loopback_only():
                ray.init(address="local", num_cpus=conf["local_cpus"] or os.cpu_count(), include_dashboard=False,
                         _node_ip_address="127.0.0.1", log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as err:
        raise ExecutorError(f"executor.address={conf['address']!r}: cannot start or join a Ray cluster: "
                            f"{err}") from err
    try:
        resources = ray.cluster_resources()
        logger.info("ray: %s, %g CPUs, %g GPUs", conf["address"] or "local cluster on 127.0.0.1",
                    resources.get("CPU", 0), resources.get("GPU", 0))
        yield
    finally:
        ray.shutdown()


@contextlib.contextmanager
def _loopback_only() -> Iterator[None]:
    from ray._private import ray_constants
    before = ray_constants.ENABLE_RAY_CLUSTER
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = before


def chunk_key(items: Sequence) -> str:
    """A name for a chunk that depends only on its items (so a retried or resumed chunk finds its parts)."""
    return hashlib.sha1(json.dumps(list(items)).encode()).hexdigest()[:12]


def map_chunks(chunk_fn: Callable, todo: Sequence, chunk_size: int, writer: H5Writer, executor: dict, label: str,
               unit: str, **kwargs) -> list:
    """Run ``chunk_fn(part_writer, items, **kwargs)`` as one Ray task per chunk of ``todo``, then merge the parts.

    ``chunk_fn`` is the stage's own function for a chunk: it adds its items to ``part_writer`` (a writer of part
    files of ``writer``'s output, named after the chunk so that a retried task finds what its earlier try
    flushed) and returns a result. Returns the results in completion order. ``chunk_fn`` and ``kwargs`` must be
    picklable (module-level functions, plain data).
    """
    ray = _ray()
    writer.flush()
    chunks = [list(todo[i:i + chunk_size]) for i in range(0, len(todo), chunk_size)]
    writer_args = {"path": str(writer.path), "config": writer.config, "what": writer.what}
    threads = executor["threads"] or executor["num_cpus"]
    with session(executor):
        remote = ray.remote(run_chunk).options(num_cpus=executor["num_cpus"], num_gpus=executor["num_gpus"],
                                               max_retries=executor["max_retries"])
        kwargs_ref = ray.put(kwargs)
        sizes = {}
        for chunk in chunks:
            sizes[remote.remote(chunk_fn, writer_args, chunk_key(chunk), chunk, threads, kwargs_ref)] = len(chunk)
        results = []
        pending = list(sizes)
        try:
            with tqdm(total=len(todo), desc=f"{label} [ray, {len(chunks)} tasks]", unit=unit) as bar:
                while pending:
                    done, pending = ray.wait(pending, num_returns=1)
                    for ref in done:
                        results.append(_get(ray, ref, label, executor["max_retries"]))
                        bar.update(sizes[ref])
        finally:
            for ref in pending:
                ray.cancel(ref)
    writer.finalize()
    return results


def run_chunk(chunk_fn: Callable, writer_args: dict, key: str, items: list, threads: int, kwargs: dict):
    """The body of every Ray task: the process set up as a command's (:func:`~loc_pipeline.runtime.cli.configure_process`; a worker that has
    already loaded torch keeps its OpenMP policy), threads set, a part writer for this chunk, ``chunk_fn`` run, parts
    flushed."""
    configure_process()
    _set_threads(threads)
    writer = H5Writer(Path(writer_args["path"]), writer_args["config"], writer_args["what"], part_prefix=f"ray-{key}")
    try:
        return chunk_fn(writer, items, **kwargs)
    finally:
        writer.flush()


def _get(ray, ref, label: str, retries: int):
    """A task's result; its own exception (e.g. an unreadable image) re-raised as itself, not wrapped."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as err:
        cause = getattr(err, "cause", None)
        if isinstance(cause, Exception):
            raise cause from None
        raise
    except ray.exceptions.RayError as err:
        raise ExecutorError(f"{label}: a Ray task failed and was retried {retries} time(s) "
                            f"({type(err).__name__}: {str(err).splitlines()[0]}); the finished parts are kept, "
                            "rerun to resume") from err


def _set_threads(threads: int) -> None:
    import cv2
    import torch
    torch.set_num_threads(int(threads))
    cv2.setNumThreads(int(threads))
