"""Load LeRobot's pi0.5 with openpi's patched transformers, without touching the installed one.

LeRobot's `PI05Pytorch` refuses to build unless transformers carries openpi's
`src/openpi/models_pytorch/transformers_replace/` files (adaRMS norms, the gated residual,
a KV cache that can be read without being extended). `use_openpi_transformers(path)` copies
the installed transformers package once into a cache folder, lays openpi's files over the
copy and puts that folder first on `sys.path`, so that the `import transformers` that
follows loads the patched copy. The installed package is never written to, and openpi's
files are read from the path the user gives (never shipped with failpatch).

Call it before anything imports transformers (lerobot's pi0.5 modules do).
"""
import hashlib
import importlib
import importlib.util
import os
import shutil
import sys
from pathlib import Path

REPLACE_SUBDIR = Path("src/openpi/models_pytorch/transformers_replace")


def find_replace_dir(openpi_src):
    """The `transformers_replace` folder: openpi_src itself, or under an openpi checkout."""
    p = Path(openpi_src)
    for cand in (p / REPLACE_SUBDIR, p / "models_pytorch" / "transformers_replace", p):
        if (cand / "models").is_dir():
            return cand
    raise FileNotFoundError(
        f"{openpi_src}: no transformers_replace/ folder (expected an openpi checkout with "
        f"{REPLACE_SUBDIR}/models/..., or that folder itself)")


def _is_patched():
    try:
        from transformers.models.siglip import check  # exists only in openpi's files
    except ImportError:
        return False
    return bool(check.check_whether_transformers_replace_is_installed_correctly())


def transformers_is_patched():
    """Whether the transformers that `import transformers` loads carries openpi's files."""
    return _is_patched()


def use_openpi_transformers(openpi_src, cache_dir=None):
    """Make `import transformers` load a patched copy; returns the folder put on sys.path.

    Raises RuntimeError when transformers is already imported unpatched (too late to
    switch) and FileNotFoundError when openpi_src has no transformers_replace/ folder.
    """
    replace = find_replace_dir(openpi_src)
    files = sorted(f for f in replace.rglob("*.py") if "__pycache__" not in f.parts)
    if "transformers" in sys.modules:
        if _is_patched():
            return None
        raise RuntimeError("transformers is already imported without openpi's files; call "
                           "use_openpi_transformers before importing lerobot or transformers")
    spec = importlib.util.find_spec("transformers")
    if spec is None or spec.origin is None:
        raise ImportError("transformers is not installed (LeRobot's pi0.5 needs 4.53.x)")
    base = Path(spec.origin).parent
    h = hashlib.sha256(str(base).encode())
    for f in [base / "__init__.py"] + files:
        h.update(str(f.relative_to(replace) if f.is_relative_to(replace) else f.name).encode())
        h.update(f.read_bytes())
    root = Path(cache_dir or os.environ.get("FAILPATCH_CACHE",
                                            Path.home() / ".cache" / "failpatch"))
    dest = root / f"openpi-transformers-{h.hexdigest()[:16]}"
    if not (dest / "transformers" / "__init__.py").exists():
        tmp = root / (dest.name + f".tmp{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(base, tmp / "transformers",
                        ignore=shutil.ignore_patterns("__pycache__"))
        for f in files:
            target = tmp / "transformers" / f.relative_to(replace)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(f, target)
        try:
            tmp.rename(dest)
        except OSError:  # another process won the race
            shutil.rmtree(tmp, ignore_errors=True)
    sys.path.insert(0, str(dest))
    importlib.invalidate_caches()
    if not _is_patched():
        raise RuntimeError(f"{dest}: the patched transformers copy does not import as patched")
    return str(dest)
