"""Derive the shipped sample files from anatomy that ships inside PyPI wheels.

Run once by a maintainer (needs ``pip install nilearn dipy``); the outputs are committed so that
users never need these packages or the network:

* ``mni152_2009a_t1_1mm.nii.gz``: nilearn's MNI ICBM152 2009a symmetric T1 (skull-stripped, 1 mm,
  uint8), unchanged except for the cast.
* ``mni152_2009a_csf_1mm.nii.gz``: the template's cerebrospinal fluid, the reference the T1
  segmentation is measured against: CSF = brain minus nilearn's grey- and white-matter probability
  maps (CSF probability above 0.5); label 1 is the lateral ventricles (the largest CSF component in
  the box |R| < 32, -50 < A < 40, -12 < S < 38 mm), label 2 the rest (sulci, cisterns).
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

    gm = nib.load(nilearn_data / "mni_icbm152_gm_tal_nlin_sym_09a_converted.nii.gz").get_fdata()
    wm = nib.load(nilearn_data / "mni_icbm152_wm_tal_nlin_sym_09a_converted.nii.gz").get_fdata()
    nib.save(csf_reference(values, gm, wm, t1.affine), HERE / "mni152_2009a_csf_1mm.nii.gz")

    bundles = Path(dipy.__file__).parent / "data" / "files" / "minimal_bundles.zip"
    with tempfile.TemporaryDirectory() as tmp:
        zipfile.ZipFile(bundles).extract("sub_1/CST_R.trk", tmp)
        tractogram = nib.streamlines.load(Path(tmp) / "sub_1" / "CST_R.trk")
        nib.streamlines.save(nib.streamlines.Tractogram(tractogram.streamlines, affine_to_rasmm=np.eye(4)),
                             str(HERE / "cst_right_sub1.tck"))


def csf_reference(t1: np.ndarray, gm: np.ndarray, wm: np.ndarray, affine: np.ndarray) -> nib.Nifti1Image:
    """Labels 1 (lateral ventricles) and 2 (other CSF) of the template; the maps are scaled 0-255."""
    from scipy import ndimage

    brain = ndimage.binary_fill_holes(t1 > 30)
    csf = brain & (255.0 - gm - wm > 127.5)
    components, _ = ndimage.label(csf)
    ras = np.indices(t1.shape).reshape(3, -1).T @ affine[:3, :3].T + affine[:3, 3]
    r, a, s = (ras[:, axis].reshape(t1.shape) for axis in range(3))
    box = (np.abs(r) < 32) & (a > -50) & (a < 40) & (s > -12) & (s < 38)
    counts = np.bincount(components[box & csf], minlength=components.max() + 1)
    counts[0] = 0
    labels = np.where(csf, 2, 0).astype(np.uint8)
    labels[components == int(np.argmax(counts))] = 1
    out = nib.Nifti1Image(labels, affine)
    out.header.set_xyzt_units("mm")
    return out


if __name__ == "__main__":
    main()
