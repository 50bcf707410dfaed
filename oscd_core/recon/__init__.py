"""Reference-scene reconstruction (METHOD.md §1): SfM with pycolmap (`recon.sfm`) and
3DGS training (`recon.train`). Import the submodules directly."""
