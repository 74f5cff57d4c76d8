"""The MCAP log: its layout (`layout`: channels, schemas, provenance), the experiment writer
(`writer`) and reader (`reader`), the chunked MCAP writer (`mcap_writer`), the reader of damaged
files (`mcap_recover`) and the live Foxglove view (`live`). Imports the core, the config models
and net's plain JSON; the report, runtime and CLI import it."""
