"""Training small Copper-Policy variants (the paper's joint objective), ``init``, and their closed-loop evaluation."""
