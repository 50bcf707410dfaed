"""oscd_core: pure algorithms of online scene change detection on 3D Gaussian Splatting.

No Prefect, no storage: every function here works on tensors and arrays and is usable
from a notebook. See ../shared/design/ARCHITECTURE.md for the layer map.
"""

__version__ = "0.1.0"
