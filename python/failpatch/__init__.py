"""failpatch: the Python side of the failpatch runtime.

- failpatch.shm: the client of `failpatch sidecar` (contract 3, iceoryx2 0.10 shared
  memory): patch one denoising step's action hidden states within a deadline, arm the
  sidecar ahead of a step, write Z straight into a loaned request, and subscribe to the
  action chunks a controller publishes.
"""

__version__ = "0.1.0"
