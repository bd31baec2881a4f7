"""tools.processes, the one launcher of the SITL and offboard processes: what it hands them."""
from pathlib import Path

from tools.processes import PairSetup


def test_files_named_relative_to_the_users_folder_reach_the_processes(tmp_path, monkeypatch):
    """The processes run in the repository; --settings/--model/--params files named relative to
    where the user typed `quadgp fly` must still be found (they were looked for in the repository)."""
    (tmp_path / "of.toml").write_text("")
    monkeypatch.chdir(tmp_path)
    s = PairSetup(out=Path("o"), settings="of.toml", model="m.npz", params="hummingbird")
    assert s.settings == str(tmp_path / "of.toml") and s.model == str(tmp_path / "m.npz")
    assert s.params == "hummingbird" and s.out == tmp_path / "o"      # a bundled name stays a name
    assert PairSetup(out=tmp_path, model="analytic").model == "analytic"
