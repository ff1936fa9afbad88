"""Fixtures shared by all test packages: real servers on free ports, the real Redis."""

import os
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import pytest
import redis

import inclet.encoder  # noqa: F401  (sets MKL's strict mode before any test runs a product)
from inclet.shared.process import free_port, start_service

__all__ = ["free_port", "running_service", "wait_until"]

REDIS_URL = os.environ.get("INCLET_TEST_REDIS_URL", "redis://127.0.0.1:6379/15")
BIN = Path(sys.executable).parent


@contextmanager
def running_service(
    command: str,
    env: dict[str, str],
    *,
    args: Sequence[str] = ("serve",),
    port: int | None = None,
    ready_path: str = "/readyz",
    timeout_s: float = 180,
) -> Iterator[str]:
    """Start `inclet-<service> serve` (or `command args`) on a free port as a real process; yield its base URL.
    (`start_service` itself yields the process too, for tests that kill it.)"""
    with start_service(command, env, args=args, port=port, ready_path=ready_path, timeout_s=timeout_s) as service:
        yield service.url


def wait_until(condition, timeout_s: float = 10, what: str = "condition") -> None:
    """Poll `condition()` until it holds; fail after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"{what} not reached within {timeout_s}s"
        time.sleep(0.05)


@pytest.fixture(scope="session")
def redis_url() -> str:
    """The real Redis (a dedicated DB number), emptied first."""
    client = redis.Redis.from_url(REDIS_URL)
    client.ping()
    client.flushdb()
    return REDIS_URL


TINY_ENCODER_ENV = {
    "INCLET_ENCODER_MODEL": "tiny-random",
    "INCLET_ENCODER_MAX_NEW_TOKENS": "24",
    "INCLET_ENCODER_TORCH_THREADS": "1",
}


@pytest.fixture(scope="session")
def tiny_encoder_url(redis_url: str) -> Iterator[str]:
    """A real encoder server with the tiny random Llama and the real Redis cache."""
    with running_service("inclet-encoder", {**TINY_ENCODER_ENV, "INCLET_ENCODER_REDIS_URL": redis_url}) as url:
        yield url


@pytest.fixture(scope="session")
def ray_cluster() -> Iterator[str]:
    """A real Ray cluster of two nodes (2 CPUs each) on this machine, shared by every test that asks for a long-lived
    cluster; yields its address (what INCLET_TRAINER_RAY_ADDRESS takes)."""
    from ray.cluster_utils import Cluster

    node = {"num_cpus": 2, "object_store_memory": 100 * 2**20}
    cluster = Cluster(initialize_head=True, connect=False, head_node_args={**node, "include_dashboard": False})
    cluster.add_node(**node)
    cluster.wait_for_nodes()
    try:
        yield cluster.address
    finally:
        cluster.shutdown()
