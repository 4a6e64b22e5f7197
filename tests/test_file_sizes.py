"""Modules stay small: a file of more than 400 lines says why in its first line."""

from __future__ import annotations

from pathlib import Path

SOURCE = Path(__file__).resolve().parents[1] / "src" / "metadreamer_rl"
LIMIT = 400
REASON = "# Over 400 lines: "


def oversized_without_reason(root: Path = SOURCE) -> list[str]:
    """Files of more than `LIMIT` lines whose first line does not give the reason."""
    found = []
    for path in sorted(root.rglob("*.py")):
        lines = path.read_text().splitlines()
        if len(lines) > LIMIT and not (lines[0].startswith(REASON) and len(lines[0]) > len(REASON)):
            found.append(f"{path.relative_to(root)} ({len(lines)} lines)")
    return found


def test_every_long_module_gives_its_reason():
    assert oversized_without_reason() == []


def test_a_long_module_without_a_reason_is_found(tmp_path):
    (tmp_path / "short.py").write_text("x = 1\n" * LIMIT)
    (tmp_path / "long.py").write_text("x = 1\n" * (LIMIT + 1))
    (tmp_path / "explained.py").write_text(REASON + "one class.\n" + "x = 1\n" * LIMIT)
    (tmp_path / "empty_reason.py").write_text(REASON + "\n" + "x = 1\n" * LIMIT)
    assert oversized_without_reason(tmp_path) == [
        "empty_reason.py (401 lines)",
        "long.py (401 lines)",
    ]
