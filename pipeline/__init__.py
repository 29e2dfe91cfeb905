"""cellscan pipeline: DAG, artefact store, configuration and the CLI."""

import os

# Arrow's default allocator, mimalloc, hands freed pages back to the OS at once, and a merge frees a
# batch of decoded frames every 16 frames: on a VM that returns free pages to its host (the bench's
# does), every batch faults its pages in anew. A 300-frame merge at 1280x720 spent 3.3-4.4 s in the
# kernel that way and took 11.8-14.4 s; with the system allocator 0.5-1.6 s and 9.2-11.7 s. Arrow
# reads the variable once, when it is first imported, so it is set here, before any stage imports
# it (``cellscan`` and ``python -m cellscan.pipeline...`` both come here first); a value already set
# is kept.
os.environ.setdefault("ARROW_DEFAULT_MEMORY_POOL", "system")
