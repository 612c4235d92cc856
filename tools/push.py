"""``cilm-push``: share a cilm dataset or a LEMURS checkpoint on the Hugging Face Hub, with its card.

Example::

    cilm-push dataset outputs/data/navigation_n6 --repo-id USER/cilm-navigation-n6 --dry-run /tmp/upload
    cilm-push dataset outputs/data/navigation_n6 --repo-id USER/cilm-navigation-n6
    cilm-push policy outputs/train/nav6 --repo-id USER/lemurs-navigation-n6 \\
        --dataset-repo-id USER/cilm-navigation-n6 --eval outputs/eval/nav6

``--dry-run OUT`` writes exactly the folder that would be uploaded, cards included, without any
network; a real push needs ``hf auth login`` and builds that folder in a temporary directory, so
nothing local is changed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tools.cli import EXIT_BAD_INPUT, run


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cilm-push", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="what", required=True)
    dataset = commands.add_parser(
        "dataset", help="a dataset folder made by cilm-generate or cilm-video2dataset"
    )
    dataset.add_argument("path", type=Path, help="the dataset folder")
    policy = commands.add_parser("policy", help="a LEMURS checkpoint")
    policy.add_argument(
        "path",
        type=Path,
        help="a training run folder (its last checkpoint), a checkpoint or a pretrained_model folder",
    )
    policy.add_argument(
        "--dataset-repo-id",
        default=None,
        help="Hub id of the training data (default: the one in train_config.json)",
    )
    policy.add_argument(
        "--eval",
        dest="eval_dirs",
        metavar="DIR",
        type=Path,
        action="append",
        default=[],
        help="a cilm-eval --output_dir whose metrics go on the card (repeatable)",
    )
    for sub in (dataset, policy):
        sub.add_argument("--repo-id", required=True, help="USER/NAME on the Hub")
        sub.add_argument("--private", action="store_true", help="create the repository private")
        sub.add_argument(
            "--dry-run", type=Path, default=None, metavar="OUT", help="write the upload folder to OUT"
        )
        sub.add_argument("--overwrite", action="store_true", help="replace an existing --dry-run folder")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        from cilm_data.hub import HubError

        try:
            if args.what == "dataset":
                from cilm_data.hub import dry_run_dataset, push_dataset

                if args.dry_run is not None:
                    out = dry_run_dataset(args.path, args.repo_id, args.dry_run, args.overwrite)
                else:
                    url = push_dataset(args.path, args.repo_id, private=args.private or None)
            else:
                from cilm_policy.hub import dry_run_policy, push_policy

                options = {"dataset_repo_id": args.dataset_repo_id, "eval_dirs": args.eval_dirs}
                if args.dry_run is not None:
                    out = dry_run_policy(args.path, args.repo_id, args.dry_run, args.overwrite, **options)
                else:
                    url = push_policy(args.path, args.repo_id, private=args.private or None, **options)
        except HubError as err:
            print(f"cilm-push: error: {err}", file=sys.stderr)
            return EXIT_BAD_INPUT
        if args.dry_run is not None:
            print(
                f"cilm-push: wrote the {args.what} upload folder for {args.repo_id} to {out} (nothing pushed)"
            )
        else:
            print(f"cilm-push: pushed {args.what} {args.path} to {url}")
        return 0

    return run("cilm-push", body)


if __name__ == "__main__":
    sys.exit(main())
