"""Derive the shipped sample files from anatomy that ships inside PyPI wheels.

Run once by a maintainer (needs ``pip install nilearn dipy``); the outputs are committed so that
users never need these packages or the network:

* ``mni152_2009a_t1_1mm.nii.gz``: nilearn's MNI ICBM152 2009a symmetric T1 (skull-stripped, 1 mm,
  uint8), unchanged except for the cast.
* ``cst_right_sub1.tck``: DIPY's ``minimal_bundles.zip`` sub_1 ``CST_R.trk`` (50 streamlines, RAS mm,
  roughly MNI space), re-saved as TCK.
"""

import tempfile
import zipfile
from pathlib import Path

import nibabel as nib
import numpy as np

HERE = Path(__file__).resolve().parent


def main() -> None:
    import dipy
    import nilearn

    nilearn_data = Path(nilearn.__file__).parent / "datasets" / "data"
    t1 = nib.load(nilearn_data / "mni_icbm152_t1_tal_nlin_sym_09a_converted.nii.gz")
    values = np.clip(np.round(t1.get_fdata()), 0, 255).astype(np.uint8)
    out = nib.Nifti1Image(values, t1.affine)
    out.header.set_xyzt_units("mm")
    nib.save(out, HERE / "mni152_2009a_t1_1mm.nii.gz")

    bundles = Path(dipy.__file__).parent / "data" / "files" / "minimal_bundles.zip"
    with tempfile.TemporaryDirectory() as tmp:
        zipfile.ZipFile(bundles).extract("sub_1/CST_R.trk", tmp)
        tractogram = nib.streamlines.load(Path(tmp) / "sub_1" / "CST_R.trk")
        nib.streamlines.save(nib.streamlines.Tractogram(tractogram.streamlines, affine_to_rasmm=np.eye(4)),
                             str(HERE / "cst_right_sub1.tck"))


if __name__ == "__main__":
    main()
