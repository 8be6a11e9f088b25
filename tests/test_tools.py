"""The command-line tools' options and the one way to start a service, without starting any service."""

from __future__ import annotations

import dataclasses
import importlib

import pytest

from common.bus import BusConfig
from common.config import ConfigError, to_environ
from common.keys import Service
from common.process import ServiceProcess, ServiceStartError, service_command, service_env
from tools import cli
from tools.options import build, env_name, parser
from tools.record import RecordConfig, ReplayConfig
from tools.router import RouterConfig
from tools.run import START_ORDER, RunConfig
from tools.schemas import SchemasConfig
from tools.spy import SpyConfig
from tools.status import StatusConfig
from tools.zenoh_config import ZenohConfigConfig

# every tool's flags as they were before the tools had config dataclasses: scripts and docs use them
FLAGS = {
    ("spy", SpyConfig): {"--count", "--timeout", "--vehicle", "--connect", "--port-base"},
    ("status", StatusConfig): {"--json", "--vehicle"},
    ("schemas", SchemasConfig): {"--write", "--check", "--out"},
    ("zenoh-config", ZenohConfigConfig): {"--out", "--vehicle", "--connect"},
    ("run", RunConfig): {"--only", "--link", "--source", "--vehicle", "--connect", "--port-base"},
    ("record", RecordConfig): {"--out", "--duration", "--count", "--vehicle"},
    ("replay", ReplayConfig): {"--speed", "--keep-vehicle", "--retime", "--only", "--include-commands", "--vehicle"},
    ("router", RouterConfig): {"--config", "--listen"},
}


def _flags(cls: type, tool: str) -> set[str]:
    return {s for a in parser(cls, tool, "")._actions for s in a.option_strings}


@pytest.mark.parametrize(("tool", "cls"), list(FLAGS))
def test_every_tool_keeps_its_flags(tool: str, cls: type):
    assert FLAGS[(tool, cls)] <= _flags(cls, tool)


def test_a_tools_own_setting_is_read_from_its_own_variable_only():
    ns = parser(SpyConfig, "spy", "", positional=("keyexpr",)).parse_args([])
    cfg = build(SpyConfig, "spy", ns, {"OMNIRACE_COUNT": "7", "OMNIRACE_SPY_TIMEOUT": "2.5",
                                       "OMNIRACE_VEHICLE": "drone2"})
    assert cfg.count == 0  # a service's OMNIRACE_COUNT is not spy's
    assert cfg.timeout == 2.5 and cfg.bus.vehicle == "drone2"  # the bus settings keep the services' names
    assert env_name("bench e2e", "no_baseline") == "OMNIRACE_BENCH_E2E_NO_BASELINE"


def test_a_flag_beats_the_variable_and_a_bad_value_names_the_tools_variable():
    p = parser(SpyConfig, "spy", "", positional=("keyexpr",))
    cfg = build(SpyConfig, "spy", p.parse_args(["hand", "--count", "3"]), {"OMNIRACE_SPY_COUNT": "9"})
    assert (cfg.keyexpr, cfg.count) == ("hand", 3)
    with pytest.raises(ConfigError, match="OMNIRACE_SPY_COUNT='many'"):
        build(SpyConfig, "spy", p.parse_args([]), {"OMNIRACE_SPY_COUNT": "many"})


def test_a_required_setting_missing_is_one_line_naming_flag_and_variable(tmp_path):
    p = parser(RecordConfig, "record", "", positional=("keyexpr",))
    with pytest.raises(ConfigError, match=r"--out \(or OMNIRACE_RECORD_OUT\) is required"):
        build(RecordConfig, "record", p.parse_args([]), {})
    cfg = build(RecordConfig, "record", p.parse_args([]), {"OMNIRACE_RECORD_OUT": str(tmp_path / "a.mcap")})
    assert cfg.out == tmp_path / "a.mcap" and cfg.keyexpr == "**"


def test_many_valued_options_take_several_words_and_repeats():
    p = parser(RunConfig, "run", "")
    assert build(RunConfig, "run", p.parse_args(["--only", "gesture", "arbiter"]), {}).only == (
        Service.GESTURE, Service.ARBITER)
    r = parser(RouterConfig, "router", "")
    assert build(RouterConfig, "router", r.parse_args(["--listen", "tcp/a:1", "--listen", "tcp/b:2"]), {}).listen == (
        "tcp/a:1", "tcp/b:2")
    with pytest.raises(SystemExit):
        p.parse_args(["--only", "camera"])


def test_run_starts_the_autopilots_stand_in_first_and_skips_it_for_a_real_link():
    assert START_ORDER == (Service.SIM, Service.FLIGHTLINK, Service.ARBITER, Service.GESTURE, Service.HANDPOSE,
                           Service.CAPTURE, Service.DASHBOARD)
    bus = BusConfig.of_this_user()
    assert RunConfig(bus).wanted == list(START_ORDER)
    assert Service.SIM not in RunConfig(bus, link="tcp:127.0.0.1:5760").wanted
    assert RunConfig(bus, only=(Service.ARBITER, Service.GESTURE)).wanted == [Service.ARBITER, Service.GESTURE]


def test_every_word_of_omnirace_names_a_function_that_exists():
    for target in [t for t, _ in (*cli.COMMANDS.values(), *cli.OWN.values(), *cli.BENCHES.values())] + \
            list(cli.SERVICE_TOOLS.values()):
        module, func = target.split(":")
        assert callable(getattr(importlib.import_module(module), func)), target
    assert set(START_ORDER) <= set(cli.COMMANDS)


def test_a_services_environment_is_its_bus_config(monkeypatch):
    monkeypatch.setenv("OMNIRACE_LISTEN", "tcp/0.0.0.0:7460")  # one process only can bind it
    monkeypatch.setenv("OMNIRACE_LEASE_S", "9")
    monkeypatch.delenv("OMNIRACE_SIGNING_KEY", raising=False)
    bus = dataclasses.replace(BusConfig.of_this_user(), vehicle="drone7", port_base=7600)
    env = service_env(bus, "DEBUG", signing=False, OMNIRACE_MODEL_DIR="/models")
    assert {k: env[k] for k in to_environ(bus) if k != "OMNIRACE_LISTEN"} == \
        {k: v for k, v in to_environ(bus).items() if k != "OMNIRACE_LISTEN"}
    assert env["OMNIRACE_LEASE_S"] == "2.0"  # the parent's config, not what its own environment said
    assert "OMNIRACE_LISTEN" not in env and "OMNIRACE_SIGNING_KEY" not in env
    assert env["OMNIRACE_LOG_LEVEL"] == "DEBUG" and env["OMNIRACE_MODEL_DIR"] == "/models"
    assert env["PYTHONUNBUFFERED"] == "1"


def test_a_service_is_named_by_the_registry():
    assert service_command(Service.ARBITER)[-2:] == ["-m", "services.arbiter"]
    with pytest.raises(ValueError):
        service_command("camera")


def test_a_process_that_ends_before_its_line_is_a_start_error_not_an_assertion():
    # `python -m this` prints a poem and exits at once
    p = ServiceProcess("poem", [], {"PATH": ""}, module="this")
    try:
        with pytest.raises(ServiceStartError, match="no line with 'not in the poem'"):
            p.wait_line("not in the poem", 30)
        assert p.wait_line("Beautiful is better than ugly", 1) > 0
    finally:
        p.terminate()
