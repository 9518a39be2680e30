"""`immp` verbs over HTTP, built on `ZooClient`: pool push, dataset upload, job submit /
watch / cancel, model card / name / alias / pull, and plan (a CSV in, a CSV out).

The server and token come from `--url` / `--token` or the environment (`IMMP_URL`,
`IMMP_TOKEN`); a user token is enough for every verb here.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from service.client import ZooClient
from service.errors import InvalidInputError
from service.plan_csv import read_histories, write_plans

DEFAULT_URL = "http://127.0.0.1:8000"


def _client(args: argparse.Namespace) -> ZooClient:
    token = args.token or os.environ.get("IMMP_TOKEN")
    if not token:
        raise InvalidInputError(
            "--token: no token given and IMMP_TOKEN is not set (`immp token create`)",
            code="missing_token",
        )
    return ZooClient(args.url or os.environ.get("IMMP_URL", DEFAULT_URL), token)


def _param(text: str) -> tuple[str, Any]:
    """`KEY=VALUE` with VALUE as JSON when it parses (numbers, true, null), else a string."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--param {text!r}: expected KEY=VALUE")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def pool_push(args: argparse.Namespace) -> int:
    with _client(args) as zoo:
        rows = zoo.push_pool(args.pool_dir)
    print(f"{len(rows)} checkpoint(s) registered or already known from {args.pool_dir}")
    return 0


def dataset_upload(args: argparse.Namespace) -> int:
    with _client(args) as zoo:
        dataset = zoo.upload_dataset(args.file, name=args.name, fps=args.fps)
    print(dataset["id"])
    print(f"samples per split: {dataset['splits']}", file=sys.stderr)
    return 0


def job_submit(args: argparse.Namespace) -> int:
    request: dict[str, Any] = {
        "architecture": args.architecture,
        "target_dataset_id": args.dataset,
        "method": args.method,
        "seed": args.seed,
        "params": dict(args.param),
    }
    if args.checkpoint:
        request["checkpoint_ids"] = args.checkpoint
    else:
        pool_filter: dict[str, Any] = {}
        if args.domain:
            pool_filter["domains"] = args.domain
        if args.selection:
            pool_filter["selections"] = args.selection
        request["pool_filter"] = pool_filter
    with _client(args) as zoo:
        job = zoo.submit_job(**request)
        if not args.watch:
            print(job["id"])
            return 0
        print(f"job {job['id']}", file=sys.stderr)
        print(zoo.watch_job(job["id"])["model_id"])
    return 0


def job_watch(args: argparse.Namespace) -> int:
    with _client(args) as zoo:
        print(zoo.watch_job(args.job_id)["model_id"])
    return 0


def job_cancel(args: argparse.Namespace) -> int:
    with _client(args) as zoo:
        print(zoo.cancel_job(args.job_id)["status"])
    return 0


def model_card(args: argparse.Namespace) -> int:
    with _client(args) as zoo:
        card = zoo.card(args.ref, markdown=not args.json)
    print(json.dumps(card, indent=2) if args.json else card)
    return 0


def model_name(args: argparse.Namespace) -> int:
    with _client(args) as zoo:
        print(zoo.name_model(args.model_id, args.name)["ref"])
    return 0


def model_alias(args: argparse.Namespace) -> int:
    with _client(args) as zoo:
        print(zoo.set_alias(args.name, args.alias, args.version)["ref"])
    return 0


def model_pull(args: argparse.Namespace) -> int:
    with _client(args) as zoo:
        print(zoo.pull_model(args.ref, args.out, file_format=args.format))
    return 0


def plan(args: argparse.Namespace) -> int:
    labels, scenes = read_histories(Path(args.histories).read_text())
    with _client(args) as zoo:
        answer = zoo.plan(args.ref, scenes)
    Path(args.out).write_text(write_plans(labels, answer["plans"]))
    print(f"{len(labels)} plan(s) by model {answer['model_id']} -> {args.out}", file=sys.stderr)
    return 0


def _verbs(subparsers: Any, name: str, help_text: str) -> Any:
    """The sub-verbs of `immp NAME`, reusing the core's parser when it has one (`pool`)."""
    parser = subparsers.choices.get(name) or subparsers.add_parser(name, help=help_text)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    return parser.add_subparsers(dest=f"{name}_verb", required=True)


def _remote(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--url", default=None, help=f"default: $IMMP_URL or {DEFAULT_URL}")
    parser.add_argument("--token", default=None, help="default: $IMMP_TOKEN")
    return parser


def register(subparsers: Any) -> None:
    push = _remote(
        _verbs(subparsers, "pool", "checkpoint pools").add_parser(
            "push", help="register every checkpoint of an `immp pretrain` pool directory"
        )
    )
    push.add_argument("pool_dir", type=Path)
    push.set_defaults(handler=pool_push)

    datasets = _verbs(subparsers, "dataset", "target recordings on a server")
    upload = _remote(datasets.add_parser("upload", help="upload a CSV frame,agent_id,x,y[,role]"))
    upload.add_argument("file", type=Path)
    upload.add_argument("--name", required=True)
    upload.add_argument(
        "--fps",
        type=float,
        required=True,
        help="readings of `frame` per second (1 for timestamps in seconds)",
    )
    upload.set_defaults(handler=dataset_upload)

    jobs = _verbs(subparsers, "job", "merge jobs on a server")
    submit = _remote(jobs.add_parser("submit", help="merge the pool for a target dataset"))
    submit.add_argument("--dataset", required=True, help="the target dataset id")
    submit.add_argument("--architecture", required=True)
    submit.add_argument("--checkpoint", action="append", help="a member id (repeatable)")
    submit.add_argument("--domain", action="append", help="pool filter: a domain (repeatable)")
    submit.add_argument("--selection", action="append", help="pool filter: a selection")
    submit.add_argument("--method", default="immp")
    submit.add_argument("--seed", type=int, default=0)
    submit.add_argument(
        "--param", type=_param, action="append", default=[], help="KEY=VALUE of the method"
    )
    submit.add_argument("--watch", action="store_true", help="wait; print the model id")
    submit.set_defaults(handler=job_submit)
    for verb, handler, help_text in (
        ("watch", job_watch, "follow a job to its end; print the model id"),
        ("cancel", job_cancel, "cancel a queued or running job"),
    ):
        parser = _remote(jobs.add_parser(verb, help=help_text))
        parser.add_argument("job_id")
        parser.set_defaults(handler=handler)

    models = _verbs(subparsers, "model", "merged models on a server")
    card = _remote(models.add_parser("card", help="print a model card (Markdown)"))
    card.add_argument("ref", help="an id, name@version, name@alias or name@latest")
    card.add_argument("--json", action="store_true")
    card.set_defaults(handler=model_card)
    name = _remote(models.add_parser("name", help="make a model the next version of a name"))
    name.add_argument("model_id")
    name.add_argument("name")
    name.set_defaults(handler=model_name)
    alias = _remote(models.add_parser("alias", help="point NAME@ALIAS at a version"))
    alias.add_argument("name")
    alias.add_argument("alias")
    alias.add_argument("version", type=int)
    alias.set_defaults(handler=model_alias)
    pull = _remote(models.add_parser("pull", help="download a model file"))
    pull.add_argument("ref")
    pull.add_argument("--out", type=Path, required=True)
    pull.add_argument("--format", choices=("safetensors", "torchscript"), default="safetensors")
    pull.set_defaults(handler=model_pull)

    plan_parser = _remote(
        subparsers.add_parser("plan", help="plan for a CSV of histories with a served model")
    )
    plan_parser.add_argument("ref", help="an id, name@version, name@alias or name@latest")
    plan_parser.add_argument("--histories", type=Path, required=True, help="scene,agent,step,x,y")
    plan_parser.add_argument("--out", type=Path, required=True, help="scene,step,x,y")
    plan_parser.set_defaults(handler=plan)
