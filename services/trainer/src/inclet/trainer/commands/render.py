"""`inclet-trainer render`: one episode of a trained run's policy, its verdict printed and its frames as a GIF."""

import argparse
import sys

from inclet.client import EncoderError
from inclet.shared.errors import plain_error
from inclet.trainer.commands.usage import EXIT_USAGE
from inclet.trainer.outputs.episodes import RenderUnavailable, render_episode
from inclet.trainer.settings import TrainerSettings


def render_command(settings: TrainerSettings, args: argparse.Namespace) -> int:
    """Render the episode and write the GIF; one line and no traceback when it cannot: exit 2 on bad input, 1
    when rendering or the encoder fails."""
    try:
        episode = render_episode(
            args.run_dir,
            args.instruction,
            args.task,
            seed=args.seed,
            connection=settings.encoder(args.encoder_url) if args.encoder_url else None,  # None: the run's own
        )
        args.out.write_bytes(episode.gif())
    except ValueError as exc:
        print(f"render: {plain_error(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except (RenderUnavailable, EncoderError, OSError) as exc:
        print(f"render: {exc}", file=sys.stderr)
        return 1
    verdict = "success" if episode.success else "no success"
    split = f"a {episode.split} instruction" if episode.split else "an instruction outside the catalogue"
    goal = f"task {episode.task}" if episode.task else f"its own mission {episode.instruction!r}"
    print(f"{verdict} on {goal} ({split}), return {episode.episode_return:.2f}")
    print(f"{len(episode.frames)} frames ({len(episode.actions)} steps), {episode.render_ms_per_frame:.1f} ms a frame")
    print(f"wrote {args.out}")
    return 0
