#!/usr/bin/env python3
"""Writes the spectral tables of calibration/data/spectra/ from the colour-science package.

Not run by CI: the CSVs it writes are committed. To regenerate:

    pip install colour-science
    python3 calibration/data/spectra/extract.py

Every table is written at 1 nm from 400 to 700 nm. Tables that colour-science holds at a
coarser step (D65 and the ColorChecker at 5 nm) are linearly interpolated here, the same rule
the Rust CSV loader uses; CIE illuminant A is evaluated from its defining formula at 1 nm.
"""

import os
import warnings

warnings.filterwarnings("ignore")

import colour  # noqa: E402
import numpy as np  # noqa: E402
from colour.characterisation import SDS_COLOURCHECKERS  # noqa: E402
from colour.colorimetry import (  # noqa: E402
    MSDS_CMFS,
    SDS_ILLUMINANTS,
    SDS_LEFS_PHOTOPIC,
    SDS_LEFS_SCOTOPIC,
    sd_CIE_standard_illuminant_A,
)

HERE = os.path.dirname(os.path.abspath(__file__))
WAVELENGTHS = np.arange(400, 701, 1)
PATCH_NAMES = [
    "dark_skin", "light_skin", "blue_sky", "foliage", "blue_flower", "bluish_green",
    "orange", "purplish_blue", "moderate_red", "purple", "yellow_green", "orange_yellow",
    "blue", "green", "red", "yellow", "magenta", "cyan",
    "white", "neutral_8", "neutral_6_5", "neutral_5", "neutral_3_5", "black",
]


def sample(sd):
    """The values of a colour SpectralDistribution at 400..=700 nm, linear between its samples."""
    return np.interp(WAVELENGTHS, sd.wavelengths, sd.values)


def write(name, source, columns):
    path = os.path.join(HERE, name)
    with open(path, "w", newline="\n") as f:
        f.write(f"# {source}\n")
        f.write(f"# Extracted with colour-science {colour.__version__} by extract.py; 1 nm, 400-700 nm.\n")
        f.write("wavelength_nm," + ",".join(c for c, _ in columns) + "\n")
        for i, wl in enumerate(WAVELENGTHS):
            cells = [f"{v[i]:.6g}" for _, v in columns]
            f.write(f"{wl}," + ",".join(cells) + "\n")
    print("wrote", path)


def main():
    cmfs = MSDS_CMFS["Stockman & Sharpe 2 Degree Cone Fundamentals"]
    cols = []
    for label, name in zip(cmfs.labels, ["L", "M", "S"]):
        sd = colour.SpectralDistribution(cmfs.values[:, cmfs.labels.index(label)], cmfs.wavelengths)
        cols.append((name, sample(sd)))
    write(
        "cones_ss2.csv",
        "Stockman & Sharpe (2000) 2-degree cone fundamentals, linear energy units, peak 1 "
        "(CVRL linss2_10e_1; the basis of the CIE 2006 physiological observer).",
        cols,
    )

    write(
        "scotopic_v_prime.csv",
        "CIE 1951 scotopic luminous efficiency function V'(lambda), peak 1 at 507 nm.",
        [("V_prime", sample(SDS_LEFS_SCOTOPIC["CIE 1951 Scotopic Standard Observer"]))],
    )

    write(
        "photopic_v_1924.csv",
        "CIE 1924 photopic luminous efficiency function V(lambda), peak 1 at 555 nm.",
        [("V", sample(SDS_LEFS_PHOTOPIC["CIE 1924 Photopic Standard Observer"]))],
    )

    write(
        "illuminant_d65.csv",
        "CIE standard illuminant D65, relative spectral power (100 at 560 nm); CIE 5 nm table "
        "linearly interpolated to 1 nm.",
        [("D65", sample(SDS_ILLUMINANTS["D65"]))],
    )

    a = sd_CIE_standard_illuminant_A(colour.SpectralShape(400, 700, 1))
    write(
        "illuminant_a.csv",
        "CIE standard illuminant A, relative spectral power (100 at 560 nm), from its defining "
        "formula (Planck, T = 2848 K with c2 = 1.435e-2 m K, i.e. 2856 K with c2 = 1.4388e-2) at 1 nm.",
        [("A", sample(a))],
    )

    cc = SDS_COLOURCHECKERS["ColorChecker N Ohta"]
    cols = []
    for (patch, sd), name in zip(cc.items(), PATCH_NAMES):
        # colour-science names the neutrals "white 9.5 (.05 D)" etc.; plain identifiers here.
        assert patch.split(" ")[0] == name.split("_")[0] or patch.startswith(name.replace("_", " ")), (patch, name)
        cols.append((name, sample(sd)))
    assert len(cols) == 24
    write(
        "colorchecker_ohta.csv",
        "Reflectances of the 24 patches of the X-Rite (Macbeth) ColorChecker Classic, "
        "measured by N. Ohta (colour-science 'ColorChecker N Ohta'); 5 nm data linearly "
        "interpolated to 1 nm. Columns in chart order, dark_skin (1) to black (24).",
        cols,
    )


if __name__ == "__main__":
    main()
