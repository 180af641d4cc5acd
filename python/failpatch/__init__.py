"""failpatch: the Python side of the failpatch runtime.

- failpatch.shm: the client of `failpatch sidecar` (contract 3, iceoryx2 0.10 shared
  memory): patch one denoising step's action hidden states within a deadline, arm the
  sidecar ahead of a step, write Z straight into a loaned request, and subscribe to the
  action chunks a controller publishes.
- failpatch.torch_hook: a forward hook on a PyTorch policy's `action_out_proj` that returns
  the sidecar's patched velocity (or the module's own output on a miss), with no change to
  the model's code. Needs torch (imported lazily; failpatch.shm works without it).
"""

__version__ = "0.1.0"
