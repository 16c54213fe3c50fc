"""The hash memo and code fingerprints."""

from __future__ import annotations

import os
from pathlib import Path

from pipeline.fingerprint import CodeFingerprinter
from pipeline.hashing import HashMemo, hash_file_contents


def _old(path: Path, seconds_ago: float = 10.0) -> None:
    t = os.stat(path).st_mtime - seconds_ago
    os.utime(path, (t, t))


def test_memo_is_keyed_by_stat(tmp_path):
    f = tmp_path / "data.bin"
    f.write_bytes(b"a" * 1000)
    _old(f)
    memo = HashMemo(tmp_path / "memo.sqlite")
    first = memo.hash_file(f)
    assert first == hash_file_contents(f)
    memo.flush()
    st = os.stat(f)
    # same size, same mtime, same inode: the memo answers without reading the file
    with open(f, "r+b") as fh:
        fh.write(b"b")
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert HashMemo(tmp_path / "memo.sqlite").hash_file(f) == first
    # a new mtime means hash again
    _old(f, 5.0)
    assert HashMemo(tmp_path / "memo.sqlite").hash_file(f) != first


def test_recently_modified_files_are_not_memoized(tmp_path):
    f = tmp_path / "fresh.txt"
    f.write_text("x")
    memo = HashMemo(tmp_path / "memo.sqlite")
    memo.hash_file(f)
    memo.flush()
    assert memo.lookup(f, os.stat(f)) is None


def test_corrupt_memo_file_is_rebuilt(tmp_path):
    db = tmp_path / "memo.sqlite"
    db.write_bytes(b"this is not sqlite" * 100)
    f = tmp_path / "x"
    f.write_text("hello")
    assert HashMemo(db).hash_file(f) == hash_file_contents(f)


def test_fingerprint_follows_project_imports_only(tmp_path):
    root = tmp_path
    (root / "pkg").mkdir()
    (root / "pkg" / "__init__.py").write_text("")
    (root / "pkg" / "a.py").write_text("import os\nimport numpy\nfrom pkg import b\nfrom . import c\n")
    (root / "pkg" / "b.py").write_text("from pkg.sub.d import thing\n")
    (root / "pkg" / "c.py").write_text("def f():\n    import pkg.e\n")
    (root / "pkg" / "e.py").write_text("X = 1\n")
    (root / "pkg" / "sub").mkdir()
    (root / "pkg" / "sub" / "__init__.py").write_text("")
    (root / "pkg" / "sub" / "d.py").write_text("thing = 1\n")
    (root / "pkg" / "unused.py").write_text("Y = 2\n")
    (root / "pipeline").mkdir()
    (root / "pipeline" / "__init__.py").write_text("")
    (root / "pkg" / "b.py").write_text("from pkg.sub.d import thing\nimport pipeline\n")
    fp = CodeFingerprinter(root).fingerprint(root / "pkg" / "a.py")
    assert sorted(fp) == [
        "pkg/__init__.py", "pkg/a.py", "pkg/b.py", "pkg/c.py", "pkg/e.py", "pkg/sub/__init__.py", "pkg/sub/d.py",
    ]
    before = fp["pkg/e.py"]
    (root / "pkg" / "e.py").write_text("# comment\nX = 1  # same code\n")
    assert CodeFingerprinter(root).fingerprint(root / "pkg" / "a.py")["pkg/e.py"] == before
    (root / "pkg" / "e.py").write_text("X = 2\n")
    assert CodeFingerprinter(root).fingerprint(root / "pkg" / "a.py")["pkg/e.py"] != before


def test_extra_code_files_are_hashed_by_bytes(tmp_path):
    (tmp_path / "m.py").write_text("x = 1\n")
    (tmp_path / "robot.urdf").write_text("<robot/>")
    fp = CodeFingerprinter(tmp_path).fingerprint(tmp_path / "m.py", ["robot.urdf"])
    assert fp["robot.urdf"] == hash_file_contents(tmp_path / "robot.urdf")
