"""models.codeid: the digest of the flight code the logs record (which code flew a flight)."""
import shutil
from pathlib import Path

from models.codeid import PACKAGES, code_digest, digest_of, source_files

REPO = Path(__file__).resolve().parents[1]


def _tree(root: Path) -> Path:
    for pkg in PACKAGES:
        (root / pkg).mkdir(parents=True)
        (root / pkg / "__init__.py").write_text("")
    (root / "offboard" / "estimator.py").write_text("RATE_DISTURBANCE = False\n")
    (root / "offboard" / "settings").mkdir()
    (root / "offboard" / "settings" / "default.toml").write_text("[estimator]\nrate_tau = 0.03\n")
    return root


def test_a_changed_source_or_setting_changes_the_digest(tmp_path):
    """The A/B of docs/performance.md ("Main's different flight"): a merge between two runs of one
    tree changed the filter, and nothing in the logs said so. Any changed, added or renamed source
    or settings file changes the digest; a copy of the tree has the same one."""
    a = _tree(tmp_path / "a")
    base = digest_of(a)
    shutil.copytree(a, tmp_path / "copy")
    assert digest_of(tmp_path / "copy") == base
    (a / "offboard" / "estimator.py").write_text("RATE_DISTURBANCE = True\n")
    changed = digest_of(a)
    assert changed != base
    (a / "offboard" / "settings" / "default.toml").write_text("[estimator]\nrate_tau = 0.04\n")
    assert digest_of(a) not in (base, changed)
    b = _tree(tmp_path / "b")
    (b / "sitl" / "native_step.c").write_text("int x;\n")
    assert digest_of(b) != base
    (b / "sitl" / "native_step.c").rename(b / "sitl" / "native_step2.c")
    renamed = digest_of(b)
    assert renamed not in (base, digest_of(tmp_path / "copy"))


def test_caches_and_other_files_do_not_count(tmp_path):
    """Byte code, logs and data beside the sources are not the code."""
    a = _tree(tmp_path / "a")
    base = digest_of(a)
    (a / "offboard" / "__pycache__").mkdir()
    (a / "offboard" / "__pycache__" / "estimator.cpython-312.pyc.toml").write_text("x")
    (a / "models" / "data").mkdir()
    (a / "models" / "data" / "model.npz").write_bytes(b"\0" * 10)
    (a / "sitl" / "flight.log").write_text("x")
    assert digest_of(a) == base
    assert all("__pycache__" not in p.parts for p in source_files(a))


def test_the_process_digest_is_this_trees():
    names = {p.relative_to(REPO).as_posix() for p in source_files(REPO)}
    assert {"offboard/estimator_c.py", "sitl/app.py", "models/codeid.py", "offboard/settings/default.toml"} <= names
    assert code_digest() == digest_of(REPO)
