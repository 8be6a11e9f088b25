"""Print the pinned requirements of OmniRace's core, or of some of its extras, one a line, from pyproject.toml.

deploy/Dockerfile installs them before it copies the code, so that a change of code rebuilds only the last,
small layer and the dependency layers stay in the build cache (they change only with pyproject.toml):

    python deploy/requirements.py pyproject.toml            # the core's dependencies
    python deploy/requirements.py pyproject.toml vision realsense   # only those of these extras
"""

from __future__ import annotations

import re
import sys
import tomllib

SELF = re.compile(r"^omnirace\[(?P<extras>[^\]]+)\]$")  # an extra that pulls other extras of the project itself


def requirements(pyproject: dict, extras: list[str]) -> list[str]:
    project = pyproject["project"]
    if not extras:
        return list(project["dependencies"])
    optional = project.get("optional-dependencies", {})
    out: list[str] = []
    todo = list(extras)
    seen: set[str] = set()
    while todo:
        extra = todo.pop(0)
        if extra in seen:
            continue
        seen.add(extra)
        if extra not in optional:
            raise SystemExit(f"requirements.py: pyproject.toml has no extra {extra!r} (it has {', '.join(optional)})")
        for req in optional[extra]:
            nested = SELF.match(req.replace(" ", ""))
            if nested:
                todo.extend(nested["extras"].split(","))
            elif req not in out:
                out.append(req)
    return out


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        sys.stdout.write(__doc__)
        return 0 if argv else 2
    with open(argv[0], "rb") as f:
        data = tomllib.load(f)
    sys.stdout.write("".join(f"{req}\n" for req in requirements(data, argv[1:])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
