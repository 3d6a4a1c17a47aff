"""The HTML pages: one self-contained page per run (:mod:`.run_report`) and per sweep
(:mod:`.sweep_report`), built from blocks (:mod:`.html`). Like the report layer they read, they
import no JAX."""
