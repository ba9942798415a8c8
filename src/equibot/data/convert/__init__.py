"""Dataset converters: other projects' demonstration formats in and out of the episode store.

=================  ==========  =====================================================  =======================
format             direction   module                                                 needs
=================  ==========  =====================================================  =======================
``dp-zarr``        in          :mod:`.dp_zarr` (Diffusion Policy's Push T replay)      zarr (core)
``robomimic-hdf5`` in          :mod:`.robomimic_hdf5` (can, square)                    h5py (``[robomimic-data]``)
``lerobot``        in and out  :mod:`.lerobot` (LeRobotDataset v3.0)                   pyarrow, pandas (``[lerobot]``)
=================  ==========  =====================================================  =======================

Every converter validates its source before writing, shows progress, raises
:class:`ConversionError` (a ``ValueError``) naming the problem and the fix, and writes its output
all or nothing (:mod:`._common`). The field mappings are in each module's docstring and in
docs/data-formats.md; ``equibot data convert`` is the command line.
"""

from equibot.data.convert._common import ConversionError
from equibot.data.convert.dp_zarr import convert_dp_zarr
from equibot.data.convert.lerobot import export_lerobot, import_lerobot
from equibot.data.convert.robomimic_hdf5 import convert_robomimic_hdf5

__all__ = ["ConversionError", "convert_dp_zarr", "convert_robomimic_hdf5", "export_lerobot", "import_lerobot",
           "INPUT_FORMATS", "OUTPUT_FORMATS"]

#: formats ``equibot data convert --from`` reads
INPUT_FORMATS = ("dp-zarr", "robomimic-hdf5", "lerobot")
#: formats ``equibot data convert --to`` writes
OUTPUT_FORMATS = ("lerobot",)
