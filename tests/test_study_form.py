"""The questionnaires' local web form, over real HTTP: the page asks every item, a complete submission is scored
and saved, an incomplete one is refused with the item named and saves nothing."""

from __future__ import annotations

import json
import subprocess
import sys
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

from common.bus import find_free_port_base
from tests.support import REPO
from tools.study import folder
from tools.study.questionnaires import score_sus

pytest.importorskip("aiohttp", reason="the dashboard extra (aiohttp) is not installed")


def answers() -> dict[str, str]:
    f = {"participant": "P02", "interface": "gesture"}
    f |= {f"tlx.{d}": "10" for d in ("mental", "physical", "temporal", "performance", "effort", "frustration")}
    f |= {f"sus.q{i}": v for i, v in enumerate("4251424152", start=1)}  # the 85 sheet
    f |= {f"ueq.q{i}": "5" for i in range(1, 27)}
    return f


def post(url: str, fields: dict[str, str]) -> tuple[int, str]:
    req = urllib.request.Request(url, data=urllib.parse.urlencode(fields).encode(), method="POST")
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()


def test_the_form_saves_a_complete_submission_only(tmp_path: Path):
    root = tmp_path / "s"
    st = folder.create(root, "2", "a,b", folder.Order.RC_FIRST, "short", 1)
    port = find_free_port_base(1)
    proc = subprocess.Popen([sys.executable, "-u", "-m", "tools.cli", "study", "form", str(root), "--port",
                             str(port)], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = proc.stdout.readline()  # said once the server listens
        assert "questionnaire form on" in line, line
        url = f"http://127.0.0.1:{port}/"
        page = urllib.request.urlopen(url, timeout=10).read().decode()
        assert page.count('name="ueq.q') == 26 * 7 and page.count('name="sus.q') == 10 * 5
        assert 'name="tlx.frustration" value="20"' in page
        bad = answers()
        del bad["ueq.q17"]
        status, body = post(url, bad)
        assert status == 400 and "q17" in body
        assert not (root / "questionnaires").exists()  # nothing of the incomplete submission saved
        status, body = post(url, answers())
        assert status == 200 and "saved P02 gesture" in body
        sus = json.loads(st.sheet_path("P02", folder.Interface.GESTURE, "sus").read_text())
        assert score_sus(sus) == 85.0
        status, body = post(url, answers())  # the same again: refused, the first kept
        assert status == 400 and "never replaced" in body
    finally:
        proc.terminate()
        proc.wait(10)
