"""Prints the scalars of a directory of TensorBoard event files as read by TensorBoard itself.

Usage: read_tensorboard.py DIR  ->  JSON on stdout: {tag: [[step, value], ...]}, each tag's
events in the order TensorBoard loads them (its files by name, each from its start). The test
suite compares this with the run's metrics.csv.
"""

import json
import sys

from tensorboard.backend.event_processing import event_accumulator


def main() -> None:
    if len(sys.argv) != 2:
        sys.exit("usage: read_tensorboard.py DIR")
    # size_guidance 0: keep every scalar, not TensorBoard's default sample of them.
    acc = event_accumulator.EventAccumulator(
        sys.argv[1], size_guidance={event_accumulator.SCALARS: 0}
    )
    acc.Reload()
    scalars = {
        tag: [[e.step, e.value] for e in acc.Scalars(tag)]
        for tag in acc.Tags()[event_accumulator.SCALARS]
    }
    json.dump(scalars, sys.stdout)


if __name__ == "__main__":
    main()
