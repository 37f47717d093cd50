"""Read-only remote views of a session: `fsd monitor` (terminal), `fsd dashboard` (web), `fsd foxglove`."""
