"""``python -m weights_convert IN OUT [--preset streamvggt_1b]``: the same conversion as ``evict3r-jax convert``,
without the tool (exit 2 with the converter's message for a file that cannot be converted)."""

import argparse
import logging
import sys

from weights_convert.convert import ConversionError
from weights_convert.files import convert_file, describe_report

DESCRIPTION = ("Convert a torch StreamVGGT checkpoint (.pth/.pt/.safetensors) into an orbax directory. Refuses, "
               "listing every offender, a checkpoint with unmapped or missing keys or wrong shapes; reports the "
               "track-head keys it skips.")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m weights_convert", description=DESCRIPTION)
    parser.add_argument("source", metavar="IN", help="torch checkpoint (.pth/.pt/.safetensors), or a hub name "
                        "hf:OWNER/REPO[/FILE][@REVISION] (hf:lch01/StreamVGGT: the released checkpoints.pth)")
    parser.add_argument("destination", metavar="OUT", help="output orbax checkpoint directory")
    parser.add_argument("--preset", default="streamvggt_1b", help="architecture (default streamvggt_1b)")
    parser.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default="info")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s: %(message)s")
    try:
        report = convert_file(args.source, args.destination, args.preset, list_all=args.log_level == "debug")
    except (ConversionError, FileNotFoundError) as error:
        sys.stderr.write(f"{parser.prog}: error: {error}\n")
        return 2
    print(f"converted {args.source} -> {args.destination} (preset {args.preset})\n{describe_report(report)}",
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
