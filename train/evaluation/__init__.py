"""The paper's comparison on the test split: scoring, the report, the figures; `cf-eval` (cli)."""
