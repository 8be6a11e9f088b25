"""Shared runtime of the OmniRace services: messages, keys, bus, service runner, config, geometry."""
