"""The five OmniRace services, one package each."""
