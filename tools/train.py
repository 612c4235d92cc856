"""``cilm-train``: train a LEMURS policy on a cilm dataset, with lerobot-train-shaped flags.

Example::

    cilm-train --dataset.root=outputs/data/navigation_n6 --policy.type=lemurs \\
        --policy.curriculum=baby_steps --steps=5000 --batch_size=100 --output_dir=outputs/train/nav6
    cilm-train --output_dir=outputs/train/nav6 --resume=true --steps=6000
"""

from __future__ import annotations

import sys

from tools.cli import run


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv

    def body() -> int:
        import cilm_policy  # noqa: F401  (registers --policy.type=lemurs)
        from cilm_policy.training import NonFiniteLossError, parse_config, train

        cfg = parse_config(argv)
        try:
            checkpoint = train(cfg)
        except NonFiniteLossError as err:
            print(f"cilm-train: error: {err}", file=sys.stderr)
            return 1
        print(f"cilm-train: done; last checkpoint {checkpoint}")
        print(f"cilm-train: training log {cfg.output_dir / 'train_log.jsonl'}")
        return 0

    return run("cilm-train", body)


if __name__ == "__main__":
    sys.exit(main())
