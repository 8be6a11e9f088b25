"""Questionnaire answers into a study folder: a CSV import, or a local web form (aiohttp on 127.0.0.1).

CSV: one row per sheet, columns `participant`, `interface` (gesture or rc), `questionnaire` (tlx, sus or ueq)
and the items: `mental, physical, temporal, performance, effort, frustration` (marks 0..20) for tlx, `q1..q10`
(1..5) for sus, `q1..q26` (1..7, in questionnaire order, as ticked: the reversed items are turned round when
scored) for ueq. Other items of a row stay empty. Every row is checked before anything is written, and a sheet
already in the folder is never replaced.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import html
import json
from pathlib import Path

from tools.study.folder import Interface, Study, StudyError
from tools.study.questionnaires import (
    SUS_TEXT,
    TLX_MARKS,
    TLX_TEXT,
    UEQ_TERMS,
    Questionnaire,
    SheetError,
    TlxDimension,
    items_of,
    score,
)


def save_sheet(study: Study, pid: str, interface: Interface, kind: Questionnaire, sheet: dict[str, int],
               check_only: bool = False) -> Path:
    study.participant(pid)
    score(kind, sheet)  # raises SheetError naming the item
    path = study.sheet_path(pid, interface, kind.value)
    if path.exists():
        raise StudyError(f"{path} exists: a sheet is never replaced")
    if not check_only:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(sheet, indent=2) + "\n")
    return path


def import_csv(study: Study, csv_path: Path) -> list[Path]:
    try:
        rows = list(csv.DictReader(csv_path.open(newline="")))
    except OSError as e:
        raise StudyError(f"{csv_path}: {e.strerror}") from None
    parsed = []
    seen = set()
    for n, r in enumerate(rows, start=2):
        where = f"{csv_path}: line {n}"
        try:
            pid = (r.get("participant") or "").strip()
            itf = Interface((r.get("interface") or "").strip())
            kind = Questionnaire((r.get("questionnaire") or "").strip())
        except ValueError as e:
            raise StudyError(f"{where}: {e}") from None
        sheet = {k: (r.get(k) or "").strip() for k in items_of(kind)}
        try:
            save_sheet(study, pid, itf, kind, sheet, check_only=True)  # type: ignore[arg-type]
        except (SheetError, StudyError) as e:
            raise StudyError(f"{where}: {e}") from None
        if (pid, itf, kind) in seen:
            raise StudyError(f"{where}: a second {kind.value} sheet for {pid} {itf.value}")
        seen.add((pid, itf, kind))
        parsed.append((pid, itf, kind, {k: int(v) for k, v in sheet.items()}))
    return [save_sheet(study, *p) for p in parsed]


# --- the local form


def _radio(name: str, lo: int, hi: int) -> str:
    return "".join(f'<label><input type="radio" name="{name}" value="{v}" required>{v}</label> '
                   for v in range(lo, hi + 1))


def form_page(study: Study, message: str = "") -> str:
    opts = "".join(f'<option value="{html.escape(p.id)}">{html.escape(p.id)} ({html.escape(p.group)})</option>'
                   for p in study.participants)
    tlx = "".join(f"<p>{html.escape(TLX_TEXT[d])}<br>0 {_radio('tlx.' + d.value, 0, TLX_MARKS)} 20</p>"
                  for d in TlxDimension)
    sus = "".join(f"<p>{i}. {html.escape(t)}<br>strongly disagree {_radio(f'sus.q{i}', 1, 5)} strongly agree</p>"
                  for i, t in enumerate(SUS_TEXT, start=1))
    ueq = "".join(f"<p>{i}. {html.escape(left)} {_radio(f'ueq.q{i}', 1, 7)} {html.escape(right)}</p>"
                  for i, (left, right) in enumerate(UEQ_TERMS, start=1))
    itf = "".join(f'<option value="{i.value}">{i.value}</option>' for i in Interface)
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>OmniRace study questionnaires</title></head>
<body><h1>Questionnaires</h1><p><b>{html.escape(message)}</b></p>
<form method="post"><p>Participant <select name="participant">{opts}</select>
Interface <select name="interface">{itf}</select></p>
<h2>NASA-TLX</h2>{tlx}<h2>SUS</h2>{sus}<h2>UEQ</h2>{ueq}<p><button type="submit">Save</button></p></form>
</body></html>"""


def save_form(study: Study, fields: dict[str, str]) -> str:
    pid = fields.get("participant", "")
    try:
        itf = Interface(fields.get("interface", ""))
    except ValueError:
        raise StudyError("choose an interface") from None
    sheets = {}
    for kind in Questionnaire:
        sheets[kind] = {k: fields.get(f"{kind.value}.{k}", "") for k in items_of(kind)}
        save_sheet(study, pid, itf, kind, sheets[kind], check_only=True)  # type: ignore[arg-type]
    for kind, sheet in sheets.items():
        save_sheet(study, pid, itf, kind, {k: int(v) for k, v in sheet.items()})
    return f"saved {pid} {itf.value}: NASA-TLX, SUS and UEQ"


def serve_form(study: Study, port: int, say=print) -> None:
    try:
        from aiohttp import web
    except ImportError:
        raise StudyError("the form needs aiohttp: pip install -e '.[dashboard]'") from None

    async def get(_request: web.Request) -> web.Response:
        return web.Response(text=form_page(study), content_type="text/html")

    async def post(request: web.Request) -> web.Response:
        fields = {k: str(v) for k, v in (await request.post()).items()}
        try:
            msg = save_form(study, fields)
        except (SheetError, StudyError) as e:
            return web.Response(text=form_page(study, f"not saved: {e}"), content_type="text/html", status=400)
        say(msg)
        return web.Response(text=form_page(study, msg), content_type="text/html")

    app = web.Application()
    app.router.add_get("/", get)
    app.router.add_post("/", post)

    async def serve() -> None:
        runner = web.AppRunner(app)
        await runner.setup()
        try:
            await web.TCPSite(runner, "127.0.0.1", port).start()
        except OSError as e:
            raise StudyError(f"--port {port}: {e.strerror}") from None
        say(f"questionnaire form on http://127.0.0.1:{port}/ (Ctrl-C to stop)")  # listening now
        try:
            await asyncio.Event().wait()
        finally:
            await runner.cleanup()

    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(serve())
