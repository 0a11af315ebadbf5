"""The scan-level measurement model: the lines of one scan share the motion correction's error."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from linesam.association import LineHypothesiser
from linesam.backends.line_ekf import LineEKF
from linesam.backends.slam_association import SLAMAssociationConfig, associate_scan
from linesam.datasets.marina.scenario import scan_joint_covariance
from linesam.geometry.lines import normalise
from linesam.geometry.transforms import between, g

Z = np.array([[4.0, 0.3], [7.0, 1.9], [3.0, -2.5]])
R = np.tile(np.diag([0.05**2, np.deg2rad(1.0) ** 2]), (3, 1, 1))


def test_joint_covariance_structure():
    s_psi, s_xy = np.deg2rad(2.0), 0.3
    # a shared heading error: every theta moves together, rho does not move
    C = scan_joint_covariance(Z, R, np.diag([0.0, 0.0, s_psi**2]))
    for i in range(3):
        np.testing.assert_allclose(C[2 * i:2 * i + 2, 2 * i:2 * i + 2],
                                   R[i] + np.diag([0.0, s_psi**2]), atol=1e-15)
        for j in range(3):
            if i != j:
                corr = C[2 * i + 1, 2 * j + 1] / np.sqrt(C[2 * i + 1, 2 * i + 1]
                                                         * C[2 * j + 1, 2 * j + 1])
                np.testing.assert_allclose(corr, s_psi**2 / (s_psi**2 + R[0, 1, 1]))
                assert C[2 * i, 2 * j] == 0.0 and C[2 * i, 2 * j + 1] == 0.0
    # a shared translation error: rho_i and rho_j correlate as the normals n_i . n_j
    C = scan_joint_covariance(Z, R, np.diag([s_xy**2, s_xy**2, 0.0]))
    n = np.stack([np.cos(Z[:, 1]), np.sin(Z[:, 1])], 1)
    for i in range(3):
        for j in range(3):
            expect = s_xy**2 * n[i] @ n[j] + (R[i, 0, 0] if i == j else 0.0)
            np.testing.assert_allclose(C[2 * i, 2 * j], expect, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(C) > 0) and np.allclose(C, C.T)


@settings(max_examples=30, deadline=None)
@given(st.floats(0.5, 30.0), st.floats(-3.1, 3.1), st.floats(-0.2, 0.2),
       st.floats(-0.2, 0.2), st.floats(-0.05, 0.05))
def test_jacobian_is_that_of_g_at_the_identity(rho, theta, dx, dy, dpsi):
    """The joint term uses d g(delta, z) / d delta at delta = 0: check against differences."""
    z = np.array([rho, theta])
    P = np.diag([1.0, 2.0, 3.0])
    C = scan_joint_covariance(z[None], np.zeros((1, 2, 2)), P)
    eps = 1e-6
    J = np.stack([(g(eps * e, z).line - g(-eps * e, z).line) / (2 * eps)
                  for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(C, J @ P @ J.T, rtol=1e-6, atol=1e-9)


def test_filter_uses_the_joint_covariance():
    """Correlated lines carry less information about the pose than independent ones."""
    pose_cov = np.diag([0.5, 0.5, np.deg2rad(5.0) ** 2])
    cfg = SLAMAssociationConfig()

    def posterior(R_joint):
        f = LineEKF(np.zeros(3), pose_cov)
        f.add_lines(Z, R)  # lines known from the first pose
        f.P[3:, 3:] = np.kron(np.eye(3), np.diag([1e-4, 1e-6]))
        f.P[:3, 3:] = f.P[3:, :3] = 0.0
        f.P[:3, :3] = pose_cov
        z = Z + [[0.02, 0.01], [0.03, 0.01], [-0.01, 0.01]]
        Rz = R if R_joint is None else np.stack(
            [R_joint[2 * i:2 * i + 2, 2 * i:2 * i + 2] for i in range(3)])
        hyp = LineHypothesiser(cfg.gate_probability, cfg.new_landmark_probability).hypothesise(
            f.x, f.P, z, Rz, R_joint)
        _nis, dof = f.process(hyp, associate_scan(hyp, cfg), z, Rz, 0)
        assert dof == 6
        return f.P[:3, :3]

    P_ind = posterior(None)
    blocks = np.zeros((6, 6))
    for i in range(3):
        blocks[2 * i:2 * i + 2, 2 * i:2 * i + 2] = R[i]
    np.testing.assert_allclose(posterior(blocks), P_ind, atol=1e-12)  # same as independent
    P_corr = posterior(scan_joint_covariance(Z, R, np.diag([0.0, 0.0, np.deg2rad(2.0) ** 2])))
    assert P_corr[2, 2] > 2.0 * P_ind[2, 2]  # the shared heading error is not averaged away


@settings(max_examples=30, deadline=None)
@given(st.floats(0.5, 30.0), st.floats(-3.1, 3.1), st.floats(-3.0, 3.0),
       st.floats(-1.0, 1.0), st.floats(-0.3, 0.3))
def test_joint_term_matches_the_motion_correction(rho, theta, ux, uy, upsi):
    """The path covariance is that of the dead-reckoned motion ``u`` from a beam's time to the
    scan's (frame at the beam's time); the beam's line reaches the scan frame through the
    inverse of ``u``. For the isotropic position covariance of the marina odometry, the
    Jacobian of that whole operation (finite differences in ``u``'s noise) gives the same
    ``J P J^T`` as the one taken at the identity on the scan-frame line."""
    z_beam = np.array([rho, theta])
    u = np.array([ux, uy, upsi])
    P = np.diag([0.08, 0.08, np.deg2rad(1.0) ** 2])

    def line_in_scan_frame(w):
        return g(between(u + w, np.zeros(3)), z_beam, signed=True).line

    eps = 1e-6
    J = np.stack([(line_in_scan_frame(eps * e) - line_in_scan_frame(-eps * e)) / (2 * eps)
                  for e in np.eye(3)], axis=1)
    z_scan = normalise(line_in_scan_frame(np.zeros(3)))
    C = scan_joint_covariance(z_scan[None], np.zeros((1, 2, 2)), P)
    np.testing.assert_allclose(C, J @ P @ J.T, rtol=1e-5, atol=1e-10)
