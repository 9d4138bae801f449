"""The private cache: a URDF's parsed chain is read back on the second run (without
yourdfpy), keyed by the file's content, and never from a folder others can write."""

import dataclasses
import json
import os
import subprocess
import sys

import pytest
from redcal.estimation import cache
from redcal.estimation.urdf import read_chain

from tests.robots import ROBOTS, robot_urdf

_, BASE, TIP = ROBOTS["ur5"]


@pytest.fixture
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    return tmp_path / "xdg" / "redcal"


@pytest.fixture
def ur5(tmp_path):
    path = tmp_path / "ur5.urdf"
    path.write_bytes(robot_urdf("ur5").read_bytes())
    return path


def test_second_read_comes_from_the_cache_without_yourdfpy(home, ur5):
    joints = read_chain(ur5, BASE, TIP)
    (entry,) = (home / "urdf").iterdir()
    assert (home / "urdf").stat().st_mode & 0o777 == 0o700 and home.stat().st_mode & 0o077 == 0
    assert entry.stat().st_mode & 0o777 == 0o600
    code = (
        "import json, sys, dataclasses; from redcal.estimation.urdf import read_chain; "
        f"j = read_chain({str(ur5)!r}, {BASE!r}, {TIP!r}); "
        "print(json.dumps(['yourdfpy' in sys.modules, [dataclasses.asdict(x) for x in j]]))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=os.environ
    )
    imported, again = json.loads(out.stdout)
    assert not imported
    assert again == json.loads(json.dumps([dataclasses.asdict(j) for j in joints]))


def test_an_edited_urdf_is_parsed_again(home, ur5):
    before = read_chain(ur5, BASE, TIP)
    text = ur5.read_text()
    old = 'xyz="0.0 0.0 0.089159"'
    assert old in text
    ur5.write_text(text.replace(old, 'xyz="0.0 0.0 0.1"', 1))
    after = read_chain(ur5, BASE, TIP)
    assert before[0].xyz[2] == pytest.approx(0.089159) and after[0].xyz[2] == pytest.approx(0.1)
    assert len(list((home / "urdf").iterdir())) == 2


def tampered(home, ur5, mode: int):
    """Cache the chain, rewrite its entry with a wrong origin, set the folder's mode."""
    truth = read_chain(ur5, BASE, TIP)
    (entry,) = (home / "urdf").iterdir()
    data = json.loads(entry.read_text())
    data[0]["xyz"] = [9.0, 9.0, 9.0]
    entry.write_text(json.dumps(data))
    (home / "urdf").chmod(mode)
    return truth


def test_entry_is_data_read_back_as_written(home, ur5):
    tampered(home, ur5, 0o700)  # the user's own folder: what it holds is used
    assert read_chain(ur5, BASE, TIP)[0].xyz == (9.0, 9.0, 9.0)


def test_folder_others_can_write_is_not_used(home, ur5):
    truth = tampered(home, ur5, 0o777)
    assert cache.cache_dir("urdf") is None
    assert read_chain(ur5, BASE, TIP) == truth


@pytest.mark.parametrize("junk", [b"", b"not json", b'[{"name": 1}]', b'{"a": 2}', b"[[1, 2]]"])
def test_unreadable_entry_is_a_miss(home, ur5, junk):
    truth = read_chain(ur5, BASE, TIP)
    (entry,) = (home / "urdf").iterdir()
    entry.write_bytes(junk)
    assert read_chain(ur5, BASE, TIP) == truth
    assert json.loads(entry.read_text())[0]["name"] == truth[0].name  # rewritten


def test_unwritable_cache_home_still_reads(tmp_path, monkeypatch, ur5):
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "file"))  # not a folder
    assert cache.cache_dir("urdf") is None
    assert read_chain(ur5, BASE, TIP)[0].name == "shoulder_pan_joint"
