"""Connecting to Ray for the collection and scoring fan-out (``--backend ray``).

``bevad collect`` and ``bevad score`` share this one connection rule: an address (or
``RAY_ADDRESS``) joins that cluster, no address starts a local instance with ``num_cpus`` CPUs,
and a process that is already connected stays as it is.

Why a wrapper around ``ray.init``: given a cluster it cannot reach, Ray retries for about
twelve minutes before it raises (20 tries of 5 s connect + 30 s handshake), which looks like a
hang. Here one try is made (``RAY_gcs_server_port_wait_time_s=1`` unless the user set it) and
the error names the address. A common cause is worth saying: Ray rewrites a loopback address
(``127.0.0.1``, ``localhost``) to the machine's own IP before it connects, so a head started
with ``ray start --head --node-ip-address=127.0.0.1`` cannot be joined through it; start the
head on the machine's IP (the default) and pass that address.
"""

from __future__ import annotations

import os

__all__ = ["RayUnavailableError", "connect_ray", "import_ray"]

INSTALL_HINT = "pip install 'bevad[ray]'"


class RayUnavailableError(RuntimeError):
    """Ray is not installed, or the given cluster cannot be reached."""


def import_ray():
    """The ``ray`` module, or :class:`RayUnavailableError` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise RayUnavailableError(f"--backend ray needs ray: {INSTALL_HINT}") from None
    return ray


def connect_ray(address: str | None, num_cpus: int):
    """Ray, connected (see the module docstring); returns the ``ray`` module.

    Raises:
        RayUnavailableError: without Ray, or when the cluster at ``address`` does not answer.
    """
    ray = import_ray()
    if ray.is_initialized():
        return ray
    address = address or os.environ.get("RAY_ADDRESS")
    if not address:
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
        return ray
    wait_key = "RAY_gcs_server_port_wait_time_s"
    own_wait = wait_key not in os.environ
    if own_wait:
        os.environ[wait_key] = "1"
    try:
        ray.init(address=address, log_to_driver=False)
    except (RuntimeError, ConnectionError) as err:
        from ray._private.services import get_node_ip_address

        host = address.rsplit(":", 1)[0]
        loopback = host in ("127.0.0.1", "localhost", "::1", "[::1]")
        hint = (
            f"; Ray connects to a loopback address through this machine's IP "
            f"({get_node_ip_address()}), so start the head without "
            "--node-ip-address=127.0.0.1 and pass its own address"
            if loopback
            else "; is `ray start --head` running there, and is its port reachable? A cluster "
            "with token authentication (Ray's default) also needs its token here: "
            "~/.ray/auth_token, RAY_AUTH_TOKEN_PATH or RAY_AUTH_TOKEN"
        )
        raise RayUnavailableError(
            f"could not connect to the Ray cluster at {address!r}{hint} ({type(err).__name__})"
        ) from err
    finally:
        if own_wait:
            os.environ.pop(wait_key, None)
    return ray
