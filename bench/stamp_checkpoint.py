"""Add the weights checksum (``weights_sha256``) to Co-MTP checkpoints saved before it existed, in place.

    python bench/stamp_checkpoint.py predictors/comtp/pretrained/*.pt

Each file is first checked as ``load_model`` checks it (format, version, config fingerprint,
weights that fit the model, same dtypes); only then is the SHA-256 of its weights
(``predictors.comtp.checkpoint.weights_checksum``) added and the file rewritten atomically.
A file that has a checksum already is verified and left untouched. New checkpoints
(``save_checkpoint``: ``coplan train``, ``bench/release_checkpoint.py``) carry it from the start.
Exit status 1 if any file was refused (the reason is printed).
"""
from __future__ import annotations

import argparse
import sys

from predictors.comtp.checkpoint import CheckpointError, stamp_checkpoint


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", help="checkpoint files (.pt) to stamp in place")
    args = parser.parse_args(argv)
    refused = 0
    for path in args.checkpoints:
        try:
            added = stamp_checkpoint(path)
        except CheckpointError as exc:
            print(f"refused: {exc}", file=sys.stderr)
            refused += 1
            continue
        print(f"{'stamped' if added else 'already stamped, verified'}: {path}")
    return 1 if refused else 0


if __name__ == "__main__":
    raise SystemExit(main())
