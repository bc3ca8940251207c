#!/usr/bin/env bash
# The release check: build the sdist and the wheel (the wheel from the sdist, so a file the sdist forgets fails
# here), show what the wheel carries, install the wheel (not editable) into a clean venv and smoke-test it from a
# folder outside the source tree: env ids, a step, the shipped goal images, the `marvl` script.
#
# Dependencies: the clean venv gets the wheel with `pip install --no-deps` and a .pth file that appends .venv's
# site-packages to its sys.path, so torch, MuJoCo, Meta-World and the rest come from .venv instead of a
# multi-GB download (a full `pip install <wheel>[metaworld,clip]` takes minutes even from pip's cache). It still
# tests the installed wheel: the venv's own site-packages comes first on sys.path, so `marvl_envs` and its
# metadata are the wheel's (asserted below), and Python does not run the .pth files inside a directory a .pth
# line adds, so .venv's editable install (a .pth pointing at the checkout) stays out. What this shortcut cannot
# show, that the wheel's dependencies resolve from an index, is checked instead: every requirement the wheel
# declares (base, [metaworld], [clip]) is met by the versions installed.
#
# Usage: bash scripts/check_wheel.sh   (WHEEL_BUDGET_MB: fail above this wheel size; KEEP=1 keeps the temp dir)
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)
PY="$REPO/.venv/bin/python"
BUDGET_MB=${WHEEL_BUDGET_MB:-25}  # issue 34: goal sets as one lossless frames.webp each
start=$SECONDS
tmp=$(mktemp -d "${TMPDIR:-/tmp}/marvl-wheel.XXXXXX")
[ "${KEEP:-0}" = 1 ] && echo "keeping $tmp" || trap 'rm -rf "$tmp"' EXIT

"$PY" -c "import build" 2>/dev/null || "$PY" -m pip install -q build  # PyPA's builder (not in [dev])
"$PY" -m build --outdir "$tmp/dist" . >"$tmp/build.log" 2>&1 || { tail -30 "$tmp/build.log"; exit 1; }
wheel=$(ls "$tmp"/dist/marvl_envs-*.whl)
sdist=$(ls "$tmp"/dist/marvl_envs-*.tar.gz)
"$PY" - "$wheel" "$sdist" "$BUDGET_MB" <<'EOF'
import os
import sys
import tarfile
import zipfile
from collections import Counter

wheel, sdist, budget = sys.argv[1], sys.argv[2], float(sys.argv[3])
z = zipfile.ZipFile(wheel)
names = z.namelist()
size = {}
for i in z.infolist():
    parts = i.filename.split("/")
    key = "/".join(parts[:3] if parts[1] == "data" else parts[:2])
    size[key] = size.get(key, 0) + i.compress_size
total = os.path.getsize(wheel)
print(f"wheel {os.path.basename(wheel)}: {total / 1e6:.1f} MB, {len(names)} files; largest parts:")
for key, n in sorted(size.items(), key=lambda kv: -kv[1])[:5]:
    print(f"  {n / 1e6:6.2f} MB  {key}")
print(f"sdist {os.path.basename(sdist)}: {os.path.getsize(sdist) / 1e6:.1f} MB, {len(tarfile.open(sdist).getnames())} files")
need = ["marvl_envs/py.typed", "marvl_envs/data/registry/metaworld_tasks.toml",
        "marvl_envs/data/goals/drawer-open/corner/manifest.json", "marvl_envs/weights/mini/model.safetensors"]
missing = [n for n in need if n not in names]
missing += [] if any(n.endswith(".dist-info/licenses/LICENSE") for n in names) else ["dist-info/licenses/LICENSE"]
assert not missing, f"the wheel lacks {missing}"
stray = [n for n in names if "__pycache__" in n or n.startswith(("tests/", "goals/", "registry/"))]
assert not stray, f"the wheel carries {stray[:5]}"
kinds = Counter(n.rsplit("/", 1)[-1] for n in names if n.startswith("marvl_envs/data/goals/"))
print(f"  goal sets: {kinds['frames.webp']} frames.webp, {kinds['manifest.json']} manifests")
others = sorted(set(kinds) - {"frames.webp", "manifest.json"})
assert not others and kinds["frames.webp"] == kinds["manifest.json"], f"goal files other than a set's two: {others}"
assert total <= budget * 1e6, f"the wheel is {total / 1e6:.1f} MB, over the {budget} MB budget"
EOF

"$PY" -m venv --without-pip "$tmp/venv"
"$PY" -m pip --python "$tmp/venv/bin/python" install -q --no-deps --no-index "$wheel"
site=$("$tmp/venv/bin/python" -c "import sysconfig; print(sysconfig.get_path('purelib'))")
"$PY" -c "import sysconfig; print(sysconfig.get_path('purelib'))" >"$site/zz-marvl-check-deps.pth"

mkdir "$tmp/outside" "$tmp/cache"
cd "$tmp/outside"  # not the source tree: nothing may come from $REPO
export MARVL_CACHE="$tmp/cache"  # empty, so the goal sets can only come from the installed package
env -u PYTHONPATH "$tmp/venv/bin/python" -I - "$tmp/venv" "$REPO" <<'EOF'
import importlib.metadata as md
import json
import sys
from pathlib import Path

from packaging.requirements import Requirement

venv, repo = Path(sys.argv[1]).resolve(), Path(sys.argv[2]).resolve()
import gymnasium as gym
import marvl_envs
from marvl_envs import catalog, goals

def inside(path, root):
    return Path(path).resolve().is_relative_to(root)

assert inside(marvl_envs.__file__, venv), marvl_envs.__file__
assert str(repo) not in {str(Path(p).resolve()) for p in sys.path if p}, sys.path  # the checkout is not importable
dist = md.distribution("marvl-envs")
assert inside(dist.locate_file("marvl_envs/__init__.py"), venv), dist.locate_file("")
assert "archive_info" in json.loads(dist.read_text("direct_url.json") or "{}"), "not installed from the wheel file"
assert dist.version == marvl_envs.__version__, (dist.version, marvl_envs.__version__)
assert Path(marvl_envs.__file__).with_name("py.typed").is_file()
unmet = []
for line in dist.requires or []:
    req = Requirement(line)
    if req.marker and not any(req.marker.evaluate({"extra": e}) for e in ("", "metaworld", "clip")):
        continue
    try:
        have = md.version(req.name)
    except md.PackageNotFoundError:
        have = None
    if have is None or not req.specifier.contains(have, prereleases=True):
        unmet.append(f"{req} (installed: {have})")
assert not unmet, f"declared requirements not met: {unmet}"

task = catalog.registry().tasks["drawer-open"]
root = goals.goals_root_for(task, "corner")
assert inside(root, venv) and root == goals.goals_dir(), root

env = gym.make("MARVL-drawer-open-v0", reward="sparse")
obs, info = env.reset(seed=0)
obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
env.close()
print(f"sparse step: reward {reward}, success {info['success']}")

env = gym.make("MARVL-drawer-open-v0", backbone="tiny-random", reward="marvl", calibration_steps=2)
env.reset(seed=0)
for _ in range(3):
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
env.close()
assert info["goal_similarity"] is not None and info["theta"] is not None, info
print(f"marvl step (tiny-random, shipped goals): reward {reward:.4f}, stage {info['stage']}")
elsewhere = [m for m, mod in sys.modules.items() if m.startswith("marvl_envs") and getattr(mod, "__file__", None)
             and not inside(mod.__file__, venv)]
assert not elsewhere, f"modules not from the installed wheel: {elsewhere}"
print(f"installed marvl-envs {dist.version} OK: {len(marvl_envs.ENV_IDS)} ids")
EOF
env -u PYTHONPATH "$tmp/venv/bin/marvl" list --ids >"$tmp/ids.txt"
head -3 "$tmp/ids.txt"
grep -qx "MARVL-drawer-open-v0" "$tmp/ids.txt"
echo "check_wheel: OK in $((SECONDS - start)) s"
