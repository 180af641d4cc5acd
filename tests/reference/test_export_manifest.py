#!/usr/bin/env python3
"""Checks of failpatch.export that need no torch (CI): the package imports without torch,
the version-2 manifest has the documented schema, its version-1 form, LeRobot's
unnormalisation, the openpi transformers overlay (on a fake transformers package), and the
CLI's one-line errors. The exporter itself (torch, lerobot) is checked by
scripts/compare_lerobot_pi05.py, outside CI.
"""
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

sys.dont_write_bytecode = True
REPO = Path(__file__).resolve().parents[2]
if str(REPO / "python") not in sys.path:
    sys.path.insert(0, str(REPO / "python"))
TMP = Path(tempfile.mkdtemp(prefix="failpatch-export-test-"))


def sample_manifest():
    from failpatch.export import manifest as M
    obs = {}
    images = []
    for i, key in enumerate(["observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb"]):
        obs[f"image_{i}"] = {"shape": [1, 3, 224, 224], "dtype": "f32"}
        obs[f"image_{i}_mask"] = {"shape": [1], "dtype": "bool"}
        images.append({"key": key, "tensor": f"image_{i}", "mask": f"image_{i}_mask",
                       "height": 224, "width": 224})
    obs["lang_tokens"] = {"shape": [1, 200], "dtype": "i64"}
    obs["lang_mask"] = {"shape": [1, 200], "dtype": "bool"}
    return M.build_manifest(
        horizon=50, action_dim=32, hidden_dim=1024, num_steps=10, n_exec=60,
        observation=obs, action_q01=[-1.0] * 7, action_q99=[1.0] * 6 + [-1.0], images=images,
        state_key="observation.state", state_q01=[-2.0] * 8, state_q99=[2.0] * 8,
        state_pad_to=32, tokenizer_file="tokenizer.json", max_length=200, pad_id=0)


def test_imports_without_torch():
    code = ("import sys; import failpatch.export, failpatch.export.manifest, "
            "failpatch.export.cli, failpatch.export.openpi_transformers; "
            "assert 'torch' not in sys.modules and 'lerobot' not in sys.modules, "
            "sorted(m for m in sys.modules if m in ('torch', 'lerobot'))")
    env = dict(os.environ, PYTHONPATH=str(REPO / "python"))
    subprocess.run([sys.executable, "-c", code], check=True, env=env)


def test_manifest_schema():
    m = sample_manifest()
    assert list(m) == ["format", "version", "horizon", "action_dim", "hidden_dim", "num_steps",
                       "n_exec", "prefix", "step", "hidden_output", "action_proj",
                       "observation", "norm", "robot_action_dims", "preprocess"], list(m)
    assert m["format"] == "failpatch-policy" and m["version"] == 2
    assert m["n_exec"] == 50  # clamped to the horizon
    assert (m["prefix"], m["step"], m["hidden_output"], m["action_proj"]) == (
        "prefix.onnx", "step.onnx", "action_hidden", "action_proj.safetensors")
    assert m["norm"]["formula"] == "lerobot" and len(m["norm"]["q01"]) == 7
    assert m["robot_action_dims"] == list(range(7))
    pp = m["preprocess"]
    assert list(pp) == ["images", "state", "prompt", "tokenizer"]
    assert pp["images"][1] == {"key": "observation.images.left_wrist_0_rgb", "tensor": "image_1",
                               "mask": "image_1_mask", "height": 224, "width": 224,
                               "resize": "lerobot_pad"}
    assert pp["state"] == {"key": "observation.state", "dim": 8, "q01": [-2.0] * 8,
                           "q99": [2.0] * 8, "pad_to": 32, "bins": 256}
    assert pp["prompt"] == {"template": "Task: {task}, State: {state};\nAction: "}
    assert pp["tokenizer"] == {"file": "tokenizer.json", "max_length": 200, "pad_id": 0,
                               "padding_side": "right", "tokens": "lang_tokens",
                               "mask": "lang_mask"}
    json.dumps(m)  # serialisable as is


def test_manifest_rejects_bad_lengths():
    from failpatch.export import manifest as M
    for kw in ({"action_q01": [0.0] * 3, "action_q99": [1.0] * 2},
               {"action_q01": [0.0] * 33, "action_q99": [1.0] * 33},
               {"state_q01": [0.0] * 40, "state_q99": [1.0] * 40}):
        args = dict(horizon=2, action_dim=32, hidden_dim=4, num_steps=1, n_exec=1,
                    observation={}, action_q01=[0.0], action_q99=[1.0], images=[],
                    state_key="s", state_q01=[0.0], state_q99=[1.0], state_pad_to=32,
                    tokenizer_file=None, max_length=8, pad_id=None)
        args.update(kw)
        try:
            M.build_manifest(**args)
        except ValueError:
            continue
        raise AssertionError(f"accepted {kw}")


def test_version1_form():
    from failpatch.export import manifest as M
    m = sample_manifest()
    v1 = M.to_version1(m)
    assert v1["version"] == 1 and "preprocess" not in v1 and "formula" not in v1["norm"]
    assert m["version"] == 2 and "preprocess" in m  # the original is untouched
    for k in ("horizon", "action_dim", "hidden_dim", "num_steps", "n_exec", "prefix", "step",
              "hidden_output", "action_proj", "observation", "robot_action_dims"):
        assert v1[k] == m[k], k
    assert v1["norm"] == {"q01": m["norm"]["q01"], "q99": m["norm"]["q99"]}
    path = M.write_manifest(str(TMP), v1, "v1.json")
    assert json.loads(Path(path).read_text()) == v1


def test_unnormalize_lerobot():
    from failpatch.export import manifest as M
    q01, q99 = [-2.0, 0.5], [2.0, 0.5]  # second dimension: q99 == q01 -> eps
    out = M.unnormalize_lerobot([[0.0, 1.0, 7.0], [-1.0, -1.0, 3.0]], q01, q99)
    exp = [[0.0, (1.0 + 1.0) * 1e-8 / 2 + 0.5, 7.0], [-2.0, 0.5, 3.0]]
    for r, e in zip(out, exp):
        for a, b in zip(r, e):
            assert abs(a - b) < 1e-15, (out, exp)


def test_openpi_overlay_on_fake_transformers():
    """The overlay copies the installed package, lays the replace files over the copy and
    leaves the installed one as it was."""
    site = TMP / "site"
    (site / "transformers" / "models" / "siglip").mkdir(parents=True)
    (site / "transformers" / "__init__.py").write_text("VERSION = 'fake'\n")
    (site / "transformers" / "models" / "__init__.py").write_text("")
    (site / "transformers" / "models" / "siglip" / "__init__.py").write_text("")
    (site / "transformers" / "models" / "siglip" / "modeling_siglip.py").write_text("X = 0\n")
    rep = TMP / "openpi" / "src/openpi/models_pytorch/transformers_replace"
    (rep / "models" / "siglip").mkdir(parents=True)
    (rep / "models" / "siglip" / "check.py").write_text(
        "def check_whether_transformers_replace_is_installed_correctly():\n    return True\n")
    (rep / "models" / "siglip" / "modeling_siglip.py").write_text("X = 1\n")
    code = (
        "import sys\n"
        "from failpatch.export.openpi_transformers import use_openpi_transformers, "
        "transformers_is_patched\n"
        f"assert not transformers_is_patched()\n"
        "import importlib; sys.modules.pop('transformers', None)\n"
        "for k in [k for k in sys.modules if k.startswith('transformers')]: del sys.modules[k]\n"
        f"d = use_openpi_transformers({str(TMP / 'openpi')!r}, cache_dir={str(TMP / 'cache')!r})\n"
        "import transformers.models.siglip.modeling_siglip as ms\n"
        "assert ms.X == 1 and transformers_is_patched(), ms.__file__\n"
        "assert ms.__file__.startswith(d), (ms.__file__, d)\n"
        "print(d)\n")
    env = dict(os.environ, PYTHONPATH=f"{REPO / 'python'}{os.pathsep}{site}")
    out = subprocess.run([sys.executable, "-c", code], check=True, env=env,
                         capture_output=True, text=True).stdout.strip()
    assert (site / "transformers/models/siglip/modeling_siglip.py").read_text() == "X = 0\n"
    assert not (site / "transformers/models/siglip/check.py").exists()
    assert Path(out, "transformers", "models", "siglip", "check.py").exists()


def test_cli_errors_are_one_line():
    env = dict(os.environ, PYTHONPATH=str(REPO / "python"))
    base = [sys.executable, "-m", "failpatch.export", "lerobot", "--policy", str(TMP / "none"),
            "--out", str(TMP / "out")]
    p = subprocess.run(base + ["--openpi-src", str(TMP / "no-openpi")], env=env,
                       capture_output=True, text=True)
    assert p.returncode == 1, (p.returncode, p.stderr)
    assert p.stderr.startswith("failpatch-export: ") and "transformers_replace" in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr
    p = subprocess.run([sys.executable, "-m", "failpatch.export", "--help"], env=env,
                       capture_output=True, text=True)
    assert p.returncode == 0 and "lerobot" in p.stdout, p.stdout


def main():
    tests = [(n, f) for n, f in sorted(globals().items()) if n.startswith("test_")]
    passed = failed = 0
    t0 = time.time()
    for name, fn in tests:
        t = time.time()
        try:
            fn()
            passed += 1
            print(f"ok   {name} ({time.time() - t:.1f} s)")
        except Exception:
            failed += 1
            print(f"FAIL {name}")
            traceback.print_exc()
    print(f"{passed} passed, {failed} failed ({time.time() - t0:.1f} s)")
    if not failed:
        shutil.rmtree(TMP, ignore_errors=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
