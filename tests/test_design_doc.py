"""docs/design.md cannot go stale on what the code can tell: its key table is `common.keys.key_table()`, its grammar
table is the shipped grammar file's rules, and every module, file or symbol it names in backticks exists (and so
does every path the README's design section names)."""

from __future__ import annotations

import re
from pathlib import Path

from common.keys import key_table
from services.arbiter.grammar import Phase, load_grammar

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "design.md"
README = ROOT / "README.md"
KEYS_SECTION = "## Keys and QoS"
GRAMMAR_SECTION = "## Grammar"
README_SECTION = "## Design in one page"
# the top-level folders of the repository whose paths the document may name
PATH_ROOTS = ("common", "services", "tools", "tests", "schemas", "deploy", "docs")
_PATH = re.compile(rf"^(?:{'|'.join(PATH_ROOTS)})/[\w./-]+$")
_DOTTED = re.compile(r"^(?:common|services|tools)(?:\.\w+)+(?:\(\))?$")


def _section(text: str, heading: str) -> str:
    start = text.index(heading)
    end = text.find("\n## ", start + len(heading))
    return text[start:] if end < 0 else text[start:end]


def _first_table(section: str) -> list[list[str]]:
    """The cells of the first markdown table in `section`, header and separator row left out."""
    rows: list[list[str]] = []
    for line in section.splitlines():
        if line.startswith("|"):
            rows.append([cell.strip() for cell in line.strip().strip("|").split("|")])
        elif rows:
            break
    return rows[2:]


def expected_key_table() -> str:
    """The key table as the document must show it (paste this when a test below fails)."""
    lines = ["| key | payload | behaviour |", "|---|---|---|"]
    lines += [f"| `{key}` | {payload} | {behaviour} |" for key, payload, behaviour in key_table()]
    return "\n".join(lines)


def grammar_rows() -> list[tuple[str, str, str]]:
    """(states, sequence, action) of each rule of the shipped grammar, as the document's table writes them."""
    rows = []
    for rule in load_grammar().rules:
        states = ", ".join(p.value for p in Phase if p in rule.states)
        action = rule.action.value
        if rule.value is not None:
            action += f" {rule.value}"
        if rule.height is not None:
            action += f" to {rule.height:g} m"
        rows.append((states, rule.describe(), action))
    return rows


def _backticked(text: str) -> set[str]:
    return set(re.findall(r"`([^`\n]+)`", text))


def _named_paths(text: str) -> set[str]:
    return {t for t in _backticked(text) if _PATH.match(t) and "<" not in t and "*" not in t}


def _module_file(parts: list[str]) -> Path | None:
    base = ROOT.joinpath(*parts)
    if base.with_suffix(".py").is_file():
        return base.with_suffix(".py")
    if (base / "__init__.py").is_file():
        return base / "__init__.py"
    return None


def _defines(source: str, name: str) -> bool:
    """Whether a module's source defines `name` at its top level or in a class (def, class, assignment)."""
    pattern = rf"^\s*(?:def|class)\s+{name}\b|^\s*{name}\s*(?::[^=\n]*)?="
    return re.search(pattern, source, re.MULTILINE) is not None


def _dotted_problem(ref: str) -> str:
    """Why `common.x.y` (a module, or a module and a name in it) does not resolve ("" when it does)."""
    parts = ref.removesuffix("()").split(".")
    for n in range(len(parts), 1, -1):  # a top-level package alone (`common`) names no module
        module = _module_file(parts[:n])
        if module is None:
            continue
        rest = parts[n:]
        if not rest:
            return ""
        source = module.read_text(encoding="utf-8")
        missing = [name for name in rest if not _defines(source, name)]
        return f"{'.'.join(parts[:n])} defines no {', '.join(missing)}" if missing else ""
    return "no such module"


def test_the_key_table_is_the_codes() -> None:
    rows = _first_table(_section(DOC.read_text(encoding="utf-8"), KEYS_SECTION))
    documented = [(key.strip("`"), payload, behaviour) for key, payload, behaviour in rows]
    assert documented == key_table(), (
        f"docs/design.md's key table differs from common.keys.key_table(); it should read:\n{expected_key_table()}")


def test_the_grammar_table_is_the_shipped_grammar() -> None:
    rows = _first_table(_section(DOC.read_text(encoding="utf-8"), GRAMMAR_SECTION))
    expected = "\n".join(f"| {s} | {q} | {a} |" for s, q, a in grammar_rows())
    assert [tuple(r) for r in rows] == grammar_rows(), (
        f"docs/design.md's grammar table differs from services/arbiter/grammar.toml; its rows should read:\n{expected}")


def test_every_path_named_exists() -> None:
    paths = _named_paths(DOC.read_text(encoding="utf-8"))
    assert len(paths) > 10, "the document names the modules it describes"
    missing = sorted(p for p in paths if not (ROOT / p).exists())
    assert not missing, f"docs/design.md names paths that do not exist: {missing}"


def test_every_path_the_readmes_design_section_names_exists() -> None:
    section = _section(README.read_text(encoding="utf-8"), README_SECTION)
    assert "(docs/design.md)" in section, "the README's design section points to docs/design.md"
    paths = _named_paths(section)
    missing = sorted(p for p in paths if not (ROOT / p).exists())
    assert not missing, f"README's design section names paths that do not exist: {missing}"


def test_every_dotted_module_named_exists() -> None:
    refs = {t for t in _backticked(DOC.read_text(encoding="utf-8")) if _DOTTED.match(t)}
    problems = {ref: why for ref in sorted(refs) if (why := _dotted_problem(ref))}
    assert not problems, f"docs/design.md names modules or names that do not exist: {problems}"


def test_the_checks_catch_a_missing_path_a_wrong_row_and_an_unknown_name() -> None:
    text = "`services/nowhere/core.py` and `common/keys.py`, `docs/<name>.md` is a pattern"
    assert _named_paths(text) == {"services/nowhere/core.py", "common/keys.py"}
    assert not (ROOT / "services/nowhere/core.py").exists()
    table = expected_key_table().replace("latest-only, like frames", "latest-only")
    rows = _first_table(f"{KEYS_SECTION}\n\n{table}\n\nprose")
    assert [(k.strip("`"), p, b) for k, p, b in rows] != key_table()
    grammar = "\n".join(["| state | sequence | action |", "|---|---|---|",
                          *(f"| {s} | {q} | {a} |" for s, q, a in grammar_rows()[1:])])
    assert [tuple(r) for r in _first_table(f"{GRAMMAR_SECTION}\n\n{grammar}\n")] != grammar_rows()
    assert _dotted_problem("common.keys.key_table()") == ""
    assert _dotted_problem("common.keys.no_such_thing") != ""
    assert _dotted_problem("common.no_such_module") == "no such module"
