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
import os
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
    if a.optional_camera:
        mark_optional(a.out, a.optional_camera)
    return 0


def mark_optional(out_dir, cameras):
    """Marks `cameras` optional in the export's preprocess recipe: the runtime then feeds a
    missing one as LeRobot does (an image of -1, a false mask) instead of refusing it."""
    from . import manifest as M
    path = os.path.join(out_dir, "policy.json")
    with open(path) as f:
        man = json.load(f)
    keys = [im["key"] for im in man["preprocess"]["images"]]
    for cam in cameras:
        if cam not in keys:
            raise ValueError(f"--optional-camera {cam}: the checkpoint's cameras are {keys}")
    if set(keys) <= set(cameras):
        raise ValueError("at least one camera must stay required (LeRobot refuses a batch without images)")
    for im in man["preprocess"]["images"]:
        im["optional"] = im["key"] in cameras
    M.write_manifest(out_dir, man)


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
    lr.add_argument("--optional-camera", action="append", default=[], metavar="KEY",
                    help="a camera the robot may not give (fed as LeRobot feeds a missing one); "
                         "repeatable; by default every camera is required")
    a = ap.parse_args(argv)
    try:
        return _lerobot(a)
    except (OSError, ValueError, KeyError, RuntimeError, ImportError) as e:
        print(f"failpatch-export: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
