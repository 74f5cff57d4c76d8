"""What a finished run means: metrics, figures, the animation and index.html from an MCAP
(`pages`), and the verdict a run exits with (`verdict`). Reads the log; writes nothing the
runtime depends on."""
