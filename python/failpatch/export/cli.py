"""`failpatch-export`: write a failpatch policy directory from a trained checkpoint.

    failpatch-export lerobot --policy PRETRAINED_DIR --out DIR [--tokenizer tokenizer.json]
        [--pad-token <pad>] [--openpi-src OPENPI_CHECKOUT] [--arch ARCH.json]

`lerobot`: a LeRobot pi0.5 checkpoint (PI05Policy.save_pretrained + the pre/post-processors'
save_pretrained). LeRobot's pi0.5 needs openpi's patched transformers: either the
environment has them installed, or --openpi-src names an openpi checkout (or its
transformers_replace/ folder) and a patched copy is made under ~/.cache/failpatch (the
installed transformers is not changed). --arch (tests only) gives the Gemma/SigLIP sizes of
a checkpoint built with failpatch.export.lerobot_pi05.architecture_override.
"""
import argparse
import json
import sys


def _lerobot(a):
    from .openpi_transformers import transformers_is_patched, use_openpi_transformers

    if a.openpi_src:
        use_openpi_transformers(a.openpi_src)
    elif not transformers_is_patched():
        print("failpatch-export: the installed transformers lacks openpi's transformers_replace "
              "files (LeRobot's pi0.5 needs them); give --openpi-src PATH_TO_OPENPI",
              file=sys.stderr)
        return 2
    from . import lerobot_pi05 as X

    spec = None
    if a.arch:
        with open(a.arch) as f:
            spec = json.load(f)
    with X.architecture_override(spec):
        X.export_lerobot_pi05(a.policy, a.out, tokenizer=a.tokenizer, pad_token=a.pad_token,
                              log=lambda s: print(s, file=sys.stderr))
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(prog="failpatch-export", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="source", required=True)
    lr = sub.add_parser("lerobot", help="a LeRobot pi0.5 checkpoint directory")
    lr.add_argument("--policy", required=True, help="PI05Policy.save_pretrained folder")
    lr.add_argument("--out", required=True, help="policy directory to write")
    lr.add_argument("--tokenizer", help="tokenizer.json (PaliGemma's) copied into the export")
    lr.add_argument("--pad-token", help="pad token (default: the tokenizer's padding or <pad>)")
    lr.add_argument("--openpi-src", help="openpi checkout (for its transformers_replace files)")
    lr.add_argument("--arch", help="JSON architecture override (tiny test models)")
    a = ap.parse_args(argv)
    try:
        return _lerobot(a)
    except (OSError, ValueError, KeyError, RuntimeError, ImportError) as e:
        print(f"failpatch-export: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
