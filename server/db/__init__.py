"""Storage of the CoilPilot server: engines and migrations (``engine``), the tables
(``models``), the hash-chained event log (``events``) and the session telemetry
(``telemetry``). The schema and formats are described in docs/storage.md."""
