"""``lead worker``: one LLM worker of the slow system.

Serves ``lead/v1/llm/worker/<id>`` (SceneQuery -> DecisionReply) with
``--concurrency K`` queries at once and a busy reply beyond that, and holds
the liveliness token ``lead/v1/llm/alive/<id>`` while it runs. Backends:
``rule`` (the default: a deterministic rule-based stand-in, not a language
model) and ``openai`` (any OpenAI-compatible ``/chat/completions`` server;
the API key comes from the variable named by ``--api-key-env``, default
``OPENAI_API_KEY``). Every ``summary_interval_s`` it logs its counts
(requests, fallbacks, cache hits, busy replies, latency); ``--log-level
debug`` adds one line per request.

On this host: ``lead worker --id w1``. On another host, as a client of the
head router over TLS: ``lead worker --id gpu-1 --config
deploy/zenoh/remote-worker.json5`` (or ``--mode client --connect
tls/HOST:7448`` with that file). Settings: ``--settings`` YAML of
:class:`services.slow_llm.config.WorkerConfig`, plus ``--set key=value``;
the flags below override both.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from schemas.topics import KeyTemplateError, check_id
from services.common.cli import (
    Shutdown,
    add_bus_arguments,
    add_settings_arguments,
    run_main,
    zenoh_settings_from_args,
)
from services.common.config import load_config
from services.common.errors import ConfigError
from services.common.log import get_logger
from services.slow_llm.config import WorkerConfig, default_cache_path

__all__ = ["build_parser", "main", "worker_config"]

_log = get_logger("worker")


def build_parser(
    parser: argparse.ArgumentParser | None = None,
) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(
        prog="lead worker",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--id", required=True, help="worker id (one key chunk)")
    parser.add_argument(
        "--backend", choices=["rule", "openai"], help="answer with (default rule)"
    )
    parser.add_argument("--base-url", help="openai: API root, e.g. http://host:8000/v1")
    parser.add_argument("--model", help="openai: model name the server knows")
    parser.add_argument(
        "--api-key-env",
        metavar="NAME",
        help="openai: environment variable with the API key (default OPENAI_API_KEY)",
    )
    parser.add_argument(
        "--concurrency", type=int, help="queries answered at once (default 1)"
    )
    parser.add_argument(
        "--cache",
        type=Path,
        metavar="PATH",
        help="openai: response cache file (default ~/.cache/lead/llm-responses.sqlite)",
    )
    parser.add_argument(
        "--no-cache", action="store_true", help="openai: do not use the response cache"
    )
    add_bus_arguments(parser)
    add_settings_arguments(parser)
    return parser


def worker_config(args: argparse.Namespace) -> WorkerConfig:
    """Defaults, then the settings file and ``--set``, then the flags."""
    flags = {
        "backend": args.backend,
        "concurrency": args.concurrency,
        "cache_path": None if args.cache is None else str(args.cache),
        "cache": False if args.no_cache else None,
        "openai.base_url": args.base_url,
        "openai.model": args.model,
        "openai.api_key_env": args.api_key_env,
    }
    # JSON is YAML: a quoted value stays a string ("qwen2.5:7b", "1.5")
    overrides = [f"{k}={json.dumps(v)}" for k, v in flags.items() if v is not None]
    return load_config(WorkerConfig, args.settings, [*args.overrides, *overrides])


def _cache_path(config: WorkerConfig) -> Path | None:
    """The response cache file in use (the rule backend has none)."""
    if config.backend != "openai" or not config.cache:
        return None
    return config.cache_path or default_cache_path()


def _backend(config: WorkerConfig) -> Any:
    from services.slow_llm.backend import RuleBackend

    if config.backend == "rule":
        return RuleBackend()
    from services.slow_llm.cache import ResponseCache
    from services.slow_llm.openai_backend import OpenAIBackend

    cache = None
    path = _cache_path(config)
    if path is not None:
        try:
            cache = ResponseCache(path)
        except Exception as exc:  # sqlite3.Error, OSError
            raise ConfigError(f"response cache {path}: {exc}") from exc
    api_key = os.environ.get(config.openai.api_key_env) or None
    return OpenAIBackend(config.openai, api_key=api_key, cache=cache)


def _serve(args: argparse.Namespace, shutdown: Shutdown) -> int:
    from services.common.zenoh_bus import ZenohBus, describe
    from services.slow_llm.service import WorkerService
    from services.slow_llm.worker import Worker

    try:
        worker_id = check_id(args.id, "worker id")
    except KeyTemplateError as exc:
        raise ConfigError(str(exc)) from exc
    config = worker_config(args)
    settings = zenoh_settings_from_args(args)
    backend = _backend(config)
    worker = Worker(
        worker_id,
        backend,
        reply_margin_s=config.reply_margin_s,
        max_deadline_s=config.max_deadline_s,
    )
    # a client with `connect.timeout_ms: -1` waits here until the router answers
    _log.info("connecting", id=worker_id, session=describe(settings))
    try:
        bus = ZenohBus(settings, run=args.run)
    except BaseException:
        worker.close()
        raise
    service = None
    try:
        service = WorkerService(bus, worker, concurrency=config.concurrency)
        _log.info(
            "worker up",
            id=worker_id,
            backend=backend.name,
            model=backend.model,
            server=getattr(backend, "server", None),
            concurrency=config.concurrency,
            cache=str(_cache_path(config)) if _cache_path(config) else None,
        )
        print("worker ready", flush=True)
        while not shutdown.wait(config.summary_interval_s):
            _log.info("worker summary", **service.summary())
        _log.info("worker stopping", signal=shutdown.signal)
    finally:
        if service is not None:
            service.close()
        else:
            worker.close()
        bus.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    return run_main("worker", args, _serve)
