"""``ukf_bag``: inspect, grade and repair rosbag2 bags.

Console script ``ukf_bag``::

    ukf_bag info BAG                 topics, types, counts, duration
    ukf_bag evaluate BAG             RMSE of /orientation against /vicon/orientation
    ukf_bag reindex [--force] BAG    rebuild metadata.yaml of a bag whose recording was killed
                                     (--force: of a damaged bag that has one)
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from imu_replay_node.common.errors import LogFormatError, one_line_errors
from ukf_orientation_node.io.bag_reader import bag_info, read_quaternions, read_truth
from ukf_orientation_node.io.bags import ORIENTATION, VICON, reindex_bag
from ukf_orientation_node.offline.evaluation import Accuracy, accuracy, markdown_table


def evaluate_bag(path: Path, estimate_topic: str = ORIENTATION, truth_topic: str = VICON
                 ) -> tuple[Accuracy, Accuracy]:
    """(yaw aligned, raw) accuracy of the estimate topic against the truth topic of a bag."""
    t_est, q_est = read_quaternions(path, estimate_topic)
    if len(t_est) == 0:
        raise LogFormatError(path, estimate_topic, "expected messages on the estimate topic, got none")
    vicon = read_truth(path, truth_topic)
    return (accuracy(q_est, t_est, vicon, yaw_aligned=True), accuracy(q_est, t_est, vicon, yaw_aligned=False))


@one_line_errors
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ukf_bag", description="Inspect and grade rosbag2 bags")
    sub = parser.add_subparsers(dest="command", required=True)
    p_info = sub.add_parser("info", help="topics, types, counts, duration")
    p_info.add_argument("bag", type=Path)
    p_eval = sub.add_parser("evaluate", help="RMSE of an orientation topic against Vicon")
    p_eval.add_argument("bag", type=Path)
    p_eval.add_argument("--estimate-topic", default=ORIENTATION)
    p_eval.add_argument("--truth-topic", default=VICON)
    p_re = sub.add_parser("reindex", help="rebuild metadata.yaml (and a complete .mcap) of a bag whose "
                                          "recording was killed")
    p_re.add_argument("bag", type=Path)
    p_re.add_argument("--force", action="store_true", help="also a bag that has a metadata.yaml (a damaged "
                      "file): rebuild it from its storage file, keeping the old metadata.yaml as metadata.yaml.orig")
    args = parser.parse_args(argv)
    if args.command == "info":
        print(bag_info(args.bag))
    elif args.command == "reindex":
        done = reindex_bag(args.bag, force=args.force)
        print(f"reindexed {args.bag}: {sum(done.counts.values())} messages ("
              + ", ".join(f"{t} {n}" for t, n in done.counts.items()) + "), read back and verified"
              + ("" if done.complete else "; the original file was cut off")
              + (f"; {done.damaged_chunks} damaged chunk{'s' if done.damaged_chunks != 1 else ''} "
                 "(CRC mismatch or unreadable records) left out" if done.damaged_chunks else "")
              + f"; the original is kept as {done.kept_as.name} (delete it once the bag reads well)")
    else:
        aligned, raw = evaluate_bag(args.bag, args.estimate_topic, args.truth_topic)
        print(markdown_table([(str(args.bag), aligned), (str(args.bag), raw)]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
