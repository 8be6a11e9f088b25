"""The user study, end to end: a study folder, its trials, the questionnaires and their statistics, the report."""
