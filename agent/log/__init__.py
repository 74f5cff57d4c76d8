"""The MCAP log: its schemas and channels (`recording`), the chunked writer (`mcap_writer`),
the reader of damaged files (`mcap_recover`) and the live Foxglove view (`live`). Imports the
core and the config models; the report, runtime and CLI import it."""
