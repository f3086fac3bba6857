"""The command-line flags of the Dask backend, and their checks; imports no dask and no bpy.

scripts/render.py adds these flags to its parser always, and imports ``farm.dask_render`` (which
imports ``distributed``) only when --dask or --workers is given: plain renders and the add-on
never need dask.
"""
from __future__ import annotations

import argparse
import os
import re
from dataclasses import dataclass
from typing import Optional

# A task renders this many subpasses.  A Dask task costs 7-13 ms of scheduling and transfer
# (issue 16's trial; scripts/bench_farm.py measures it), a tiny subpass 30-100 ms: four per task
# keeps the overhead to a few percent and still gives two workers several tasks each at K = 16.
DEFAULT_CHUNK_SIZE = 4
CONNECT_TIMEOUT_S = 5.0  # an unreachable scheduler is reported after this long, not Dask's 30 s


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("Dask distributed (pip install -r requirements-farm.txt)")
    where = g.add_mutually_exclusive_group()
    where.add_argument("--dask", metavar="ADDRESS",
                       help="render on an existing Dask scheduler, tcp://HOST:PORT or tls://HOST:PORT; it and its "
                            "workers need this checkout on PYTHONPATH, the workers bpy and the .blend at the same path")
    where.add_argument("--workers", type=int, metavar="N",
                       help="start a local Dask cluster of N worker processes (bound to 127.0.0.1)")
    g.add_argument("--chunk-size", type=int, default=None, metavar="C",
                   help=f"subpasses per Dask task (default {DEFAULT_CHUNK_SIZE})")
    g.add_argument("--tls-ca-file", metavar="PEM", help="CA certificate for a tls:// scheduler")
    g.add_argument("--tls-cert", metavar="PEM", help="client certificate for a tls:// scheduler")
    g.add_argument("--tls-key", metavar="PEM", help="client private key for a tls:// scheduler")


@dataclass(frozen=True)
class FarmOptions:
    address: Optional[str]  # None: a local cluster of ``workers`` processes
    workers: Optional[int]
    chunk_size: int
    tls_ca_file: Optional[str] = None
    tls_cert: Optional[str] = None
    tls_key: Optional[str] = None

    def security(self):
        """Dask's ``Security`` for a tls:// address: the flags' certificates, or (no flags) the
        Dask config's ``distributed.comm.tls.*``; None for tcp:// and local clusters."""
        if self.address is None or not self.address.startswith("tls://"):
            return None
        from distributed.security import Security

        if not (self.tls_ca_file or self.tls_cert or self.tls_key):
            return Security()  # reads the certificates from the Dask config
        return Security(tls_ca_file=self.tls_ca_file, tls_client_cert=self.tls_cert,
                        tls_client_key=self.tls_key, require_encryption=True)


def options_from_args(args) -> Optional[FarmOptions]:
    """The farm options, None without --dask/--workers; ValueError naming a bad value."""
    tls = {f: getattr(args, f.replace("-", "_"), None) for f in ("tls-ca-file", "tls-cert", "tls-key")}
    chunk = getattr(args, "chunk_size", None)
    address, workers = getattr(args, "dask", None), getattr(args, "workers", None)
    if address is None and workers is None:
        for flag, value in [("chunk-size", chunk), *tls.items()]:
            if value is not None:
                raise ValueError(f"--{flag} {value!r} needs --dask ADDRESS or --workers N")
        return None
    if chunk is not None and chunk < 1:
        raise ValueError(f"--chunk-size {chunk!r} must be at least 1")
    if workers is not None:
        if workers < 1:
            raise ValueError(f"--workers {workers!r} must be at least 1")
        given = [f for f, v in tls.items() if v is not None]
        if given:
            raise ValueError(f"--{given[0]} is for a remote tls:// scheduler (--dask), not --workers")
    else:
        if not re.fullmatch(r"(tcp|tls)://[^\s/]+:\d+", address):
            raise ValueError(f"--dask {address!r} must look like tcp://HOST:PORT or tls://HOST:PORT")
        given = [f for f, v in tls.items() if v is not None]
        if given and not address.startswith("tls://"):
            raise ValueError(f"--{given[0]} needs a tls:// scheduler address, not --dask {address!r}")
        if given and not all(tls.values()):
            missing = [f for f, v in tls.items() if v is None]
            raise ValueError(f"--{given[0]} needs --{missing[0]} too (CA file, certificate and key)")
        for flag, value in tls.items():
            if value is not None and not os.path.isfile(value):
                raise ValueError(f"--{flag} {value!r} is not a file")
    return FarmOptions(address, workers, chunk or DEFAULT_CHUNK_SIZE, tls["tls-ca-file"], tls["tls-cert"],
                       tls["tls-key"])


def check_combination(args) -> None:
    """What the Dask backend does not do (yet), refused before anything starts."""
    from addon.core import capabilities, cli, error

    capabilities.check(args.mode, ["farm"] + [name for name, on in (
        ("cache", args.cache), ("refilter", args.refilter), ("adaptive", args.adaptive),
        ("partial", getattr(args, "partial", None))) if on] + error.features(**cli.reconstruction_options(args)))
    if args.subpass_map:  # an output of adaptive renders, which the table refused already
        raise ValueError("--subpass-map is not supported with --dask/--workers (render without them)")
