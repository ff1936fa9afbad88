"""`inclet-trainer evaluate-vectors`: the offline quality of an encoder's task vectors (`vectors.quality`)."""

import argparse
import sys
from typing import Any

from inclet.client import EncoderError
from inclet.envs.instructions import ENVS
from inclet.shared import schemas
from inclet.shared.errors import plain_error
from inclet.trainer.commands.usage import EXIT_USAGE
from inclet.trainer.settings import TrainerSettings
from inclet.trainer.vectors.quality.evaluate import DEFAULT_METHODS, evaluate
from inclet.trainer.vectors.quality.sets import instruction_sets


def evaluate_vectors_command(settings: TrainerSettings, args: argparse.Namespace, options: dict[str, Any]) -> int:
    """`inclet-trainer evaluate-vectors`: encode every instruction set, score and draw; exit 1 on encoder errors."""
    methods = args.methods or DEFAULT_METHODS
    try:
        for method in methods:  # the service's own schema: its bounds, before any request
            schemas.EncodeOptions(method=method, **options)
        if args.components < 0:
            raise ValueError(f"--components must be 0 (not scored) or more, not {args.components}")
        bad_envs = [e for e in args.envs if e not in ENVS]
        if bad_envs:
            raise ValueError(f"unknown envs {bad_envs}; expected some of {list(ENVS)}")
        for env in args.envs:
            train = instruction_sets(env, "none")["train"]
            if args.components >= len(train):
                raise ValueError(f"--components {args.components}: {env} has {len(train)} train instructions, "
                                 f"so at most {len(train) - 1} principal components")  # fmt: skip
    except (ValueError, TypeError) as exc:  # pydantic's ValidationError is a ValueError
        print(f"evaluate-vectors: {plain_error(exc)}", file=sys.stderr)
        return EXIT_USAGE
    try:
        with settings.encoder(args.encoder_url).client() as client:
            results = evaluate(client, args.envs, methods, options, args.out, args.components or None, args.hard_part)
    except EncoderError as exc:
        print(f"the encoder failed: {exc}", file=sys.stderr)
        return 1
    print(f"{results['model']}: {args.out / 'results.md'}")
    return 0
