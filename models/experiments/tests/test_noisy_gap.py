import numpy as np

import noisy_gap


def right_angle_edge(spacing=0.1, size=2.0):
    """The floor z = 0 and the wall x = 0 meeting at x = z = 0, on a grid, with their normals and sharp labels."""
    g = np.arange(spacing / 2, size, spacing)
    u, v = [a.ravel() for a in np.meshgrid(g, g)]
    floor = np.c_[u, v, np.zeros_like(u)]
    wall = np.c_[np.zeros_like(u), v, u]
    points = np.r_[floor, wall]
    normals = np.r_[np.tile([0.0, 0, 1], (len(u), 1)), np.tile([1.0, 0, 0], (len(u), 1))]
    sharp = np.maximum(points[:, 0], points[:, 2]) < spacing  # within one spacing of the edge
    return points, normals, sharp


def test_error_kinds_tell_a_bisector_from_the_wrong_face():
    points, truth, sharp = right_angle_edge()
    assert noisy_gap.error_kinds(truth, points, truth, sharp, 0.1) == (0.0, 0.0)
    bisector = np.tile(np.array([1.0, 0, 1]) / np.sqrt(2), (len(points), 1))
    assert noisy_gap.error_kinds(bisector, points, truth, sharp, 0.1) == (1.0, 0.0)
    swapped = truth[:, [2, 1, 0]]  # each point given the other face's normal
    assert noisy_gap.error_kinds(swapped, points, truth, sharp, 0.1) == (0.0, 1.0)


def test_tensor_mean_is_blind_to_sign_and_halves_two_directions():
    n = np.array([[0.0, 0, 1], [0, 0, 1]])
    assert np.allclose(np.abs(noisy_gap.tensor_mean(n, -n)), n)
    a, b = np.array([[1.0, 0, 0]]), np.array([[np.cos(0.4), np.sin(0.4), 0]])
    m = noisy_gap.tensor_mean(a, b)[0]
    assert np.isclose(abs(m @ [np.cos(0.2), np.sin(0.2), 0]), 1.0)


def test_denoising_flattens_a_noisy_plane_and_keeps_the_edge():
    points, truth, sharp = right_angle_edge()
    rng = np.random.default_rng(0)
    noisy = points + truth * rng.normal(scale=0.05, size=(len(points), 1))
    moved = noisy_gap.move_along_normals(noisy, truth, 0.1)
    before, after = (np.abs(((p - points) * truth).sum(1)) for p in (noisy, moved))  # heights off their own face
    assert after.mean() < 0.5 * before.mean()
    assert after[sharp].mean() < 0.6 * before[sharp].mean()
    assert np.allclose(noisy_gap.move_along_normals(points, truth, 0.1), points, atol=1e-6)
