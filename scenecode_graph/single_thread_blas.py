"""Imported first by the geometry CLIs (run_sequence, fuse_labels, two_view), before numpy: its
BLAS runs on one thread unless the user set ``OPENBLAS_NUM_THREADS``. The dense factors' normal
equations are small (~100 columns, chunks of 4096 rows) and a second thread costs more in
synchronisation than it gives: the quick start took 80 s with two threads and 64 s with one on
the project's idle 2-core machine, with the same figures (session 18; a review measured the
final refinement at 51 s against 7.5 s on a loaded machine). Importing the package alone does
not set it (only these CLIs do, and processes they start inherit it); torch's own threads are
left alone (the network's convolutions use both). benchmarks.label_fusion sets the same for
its worker processes."""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
