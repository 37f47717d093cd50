"""fsd services: one package per service, each with a `run(cfg, name, stop)` entry."""
