"""Training: the paper's recipe and a CPU-sized lite recipe, samples, loss, DDP-ready trainer."""
