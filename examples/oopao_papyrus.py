"""A PAPYRUS-like OOPAO model (T152 telescope, ALPAO DM241, modulated pyramid) served as the po4ao plant.

The script builds its OOPAO objects as any OOPAO script does, then hands them to
`po4ao.plant.oopao.serve`, which runs po4ao-plant on them (same command line, same protocol):

    python examples/oopao_papyrus.py --standalone --frames 2000      # closed loop on the plant's integrator
    python examples/oopao_papyrus.py --loop papyrus --listen tcp/0.0.0.0:7447
    po4ao-actor --loop papyrus --connect tcp/127.0.0.1:7447 --controller integrator   # in another shell

Needs OOPAO: pip install 'po4ao[oopao]'.
"""

from OOPAO.Atmosphere import Atmosphere
from OOPAO.calibration.compute_KL_modal_basis import compute_KL_basis
from OOPAO.DeformableMirror import DeformableMirror
from OOPAO.Pyramid import Pyramid
from OOPAO.Source import Source
from OOPAO.Telescope import Telescope

from po4ao.common.geometry import DMGeometry
from po4ao.plant.oopao import serve


def main() -> int:
    tel = Telescope(resolution=60, diameter=1.52, samplingTime=1 / 500, centralObstruction=0.0)
    ngs = Source(optBand="R2", magnitude=5)  # 650 nm, 300 nm wide: the 400-900 nm WFS band
    ngs * tel
    atm = Atmosphere(telescope=tel, r0=0.10, L0=30, fractionalR0=[0.45, 0.1, 0.1, 0.25, 0.1],
                     windSpeed=[5, 4, 8, 10, 2], windDirection=[0, 72, 144, 216, 288],
                     altitude=[0, 1000, 5000, 10000, 12000])
    atm.initializeAtmosphere(tel)
    pitch = tel.D / 15  # the effective 15 x 15 DM across the pupil
    dm = DeformableMirror(telescope=tel, nSubap=15, mechCoupling=0.36, pitch=pitch,
                          coordinates=DMGeometry(17, 241).positions * pitch)  # the DM241's 241 actuators
    wfs = Pyramid(nSubap=30, telescope=tel, modulation=5, lightRatio=0.5, n_pix_separation=2, n_pix_edge=1,
                  postProcessing="slopesMaps_incidence_flux", nTheta_user_defined=16)
    wfs.cam.photonNoise, wfs.cam.readoutNoise = True, 0.3  # photon noise, 0.3 e- read noise
    M2C = compute_KL_basis(tel, atm, dm, lim=0)[:, :195]  # KL modes as DM coefficients [m]
    # delay 2 frames (OOPAO's `frame_delay = 2`); the command line may add --set control.gain=0.4 etc.
    return serve(tel=tel, atm=atm, dm=dm, wfs=wfs, M2C=M2C, ngs=ngs, loop={"delay_frames": 2})


if __name__ == "__main__":
    raise SystemExit(main())
