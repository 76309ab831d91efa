"""Relabelling: z-scores within bags and SR / FR / IR labels, against hand-computed numbers."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax.mil.relabel import FR, IGNORE, IR, SR, attention_zscore, class_counts, nearest_z_index, relabel

P = 0.0  # padding value: irrelevant by construction

# Hand-worked bags (L = 6), population std (ddof = 0):
#  0 success [0, 0, 0, 0, 1 | pad]: mean 0.2, std 0.4, z = [-0.5 x4, 2.0].
#  1 failure [.1, .1, .1, .7 | pad pad]: mean .25, std sqrt(.0675) = .259808, z = [-0.57735 x3, 1.73205].
#  2 success [.25 x4 | pad pad]: std 0 -> all z = 0 (never relevant).
#  3 failure [1 | pad x5]: a single instance, std 0.
#  4 failure: all padding.
#  5 failure [.05 x4, .3, .5]: mean 1/6, std sqrt(660)/(60 sqrt 6) = .174801,
#    z = [-0.66742 x4, 0.76277, 1.90692].
ATTENTION = np.array([
    [0, 0, 0, 0, 1, P],
    [.1, .1, .1, .7, P, P],
    [.25, .25, .25, .25, P, P],
    [1, P, P, P, P, P],
    [P] * 6,
    [.05, .05, .05, .05, .3, .5],
], np.float32)
LENGTHS = [5, 4, 4, 1, 0, 6]
MASK = np.arange(6)[None, :] < np.array(LENGTHS)[:, None]
SUCCESS = np.array([True, False, True, False, False, False])
Z_EXPECTED = np.array([
    [-.5, -.5, -.5, -.5, 2.0, 0],
    [-.57735, -.57735, -.57735, 1.73205, 0, 0],
    [0] * 6,
    [0] * 6,
    [0] * 6,
    [-.66742, -.66742, -.66742, -.66742, .76277, 1.90692],
])
TAUS = np.array([1.5, 1.75, 2.25], np.float32)


def _expected_labels():
  base = np.where(MASK, IR, IGNORE)
  out = np.stack([base.copy() for _ in TAUS])
  out[0, 0, 4] = SR   # z 2.0   > 1.5
  out[0, 1, 3] = FR   # z 1.732 > 1.5
  out[0, 5, 5] = FR   # z 1.907 > 1.5
  out[1, 0, 4] = SR   # z 2.0   > 1.75
  out[1, 5, 5] = FR   # z 1.907 > 1.75; z 1.732 is not
  return out          # tau 2.25: nothing relevant


def test_zscore_matches_hand_computation():
  np.testing.assert_allclose(attention_zscore(ATTENTION, MASK), Z_EXPECTED, atol=1e-4)


def test_relabel_grid_matches_hand_computation():
  labels = relabel(ATTENTION, MASK, SUCCESS, TAUS)
  assert labels.shape == (3, 6, 6) and labels.dtype == jnp.int32
  np.testing.assert_array_equal(labels, _expected_labels())


def test_scalar_threshold_gives_one_label_set():
  labels = relabel(ATTENTION, MASK, SUCCESS, 1.75)
  assert labels.shape == (6, 6)
  np.testing.assert_array_equal(labels, _expected_labels()[1])


def test_class_counts_per_threshold():
  labels = relabel(ATTENTION, MASK, SUCCESS, TAUS)
  # 20 valid instances in all.
  np.testing.assert_array_equal(class_counts(labels, MASK), [[1, 2, 17], [1, 1, 18], [0, 0, 20]])
  np.testing.assert_array_equal(class_counts(labels[0], MASK), [1, 2, 17])


def test_rounding_noise_in_flat_attention_is_not_relevance():
  # Equal attention off by one ulp would otherwise have z = sqrt(6) = 2.45 at the odd entry.
  att = np.full((1, 7), np.float32(1 / 7))
  att[0, 3] = np.nextafter(att[0, 3], np.float32(1))
  labels = relabel(att, np.ones((1, 7), bool), np.array([True]), 2.0)
  np.testing.assert_array_equal(labels, np.full((1, 7), IR))


def test_relabel_jits_with_traced_threshold():
  fn = jax.jit(relabel)
  np.testing.assert_array_equal(fn(ATTENTION, MASK, SUCCESS, jnp.asarray(TAUS)), _expected_labels())


def test_bad_shapes_raise():
  with pytest.raises(ValueError, match="mask"):
    relabel(ATTENTION, MASK[:, :5], SUCCESS, 2.0)
  with pytest.raises(ValueError, match="success"):
    relabel(ATTENTION, MASK, SUCCESS[:5], 2.0)
  with pytest.raises(ValueError, match="z must"):
    relabel(ATTENTION, MASK, SUCCESS, np.ones((2, 2)))
  with pytest.raises(ValueError, match="attention"):
    relabel(ATTENTION[0], MASK[0], SUCCESS, 2.0)


def test_too_short_bags_can_never_be_labelled():
  """A 3-instance bag reaches z = sqrt(2) at most: at z 1.5 (and 2) no attention labels it, at z 1.0
  its spike does; the count agrees with relabel on the most peaked attention each bag can have."""
  from ppguide_jax.mil.relabel import too_short_to_label
  lengths = np.array([3, 3, 4, 6, 11])
  mask = np.arange(12)[None, :] < lengths[:, None]
  short = np.asarray(too_short_to_label(mask, jnp.asarray([1.0, 1.5, 2.0])))
  np.testing.assert_array_equal(short, [[False, False, False, False, False],   # n <= 2
                                        [True, True, False, False, False],     # n <= 3.25
                                        [True, True, True, False, False]])     # n <= 5
  assert np.asarray(too_short_to_label(mask, 1.5)).tolist() == short[1].tolist()
  # One spike per bag: its z-score is sqrt(n - 1), the most any attention reaches.
  spike = np.where(np.arange(12)[None, :] == 0, 1.0, 0.01) * mask
  labels = np.asarray(relabel(jnp.asarray(spike), jnp.asarray(mask), jnp.ones(5, bool), jnp.asarray([1.0, 1.5, 2.0])))
  labelled = (labels == SR).any(axis=-1)
  np.testing.assert_array_equal(labelled, ~short)


def test_label_values_are_the_classifiers_contract():
  # The guide classifier trains on labels >= 0 and skips -1: padding must be -1, the classes 0..2.
  assert (SR, FR, IR, IGNORE) == (0, 1, 2, -1)


def test_threshold_is_strict_at_an_exact_z_score():
  # Two valid instances [0, 1]: mean 0.5, std 0.5 (ddof 0), z = -1 and +1 exactly in float32.
  att, mask = np.array([[0.0, 1.0, P]], np.float32), np.array([[True, True, False]])
  np.testing.assert_array_equal(attention_zscore(att, mask), [[-1.0, 1.0, 0.0]])
  np.testing.assert_array_equal(relabel(att, mask, np.array([True]), 1.0), [[IR, IR, IGNORE]])
  np.testing.assert_array_equal(relabel(att, mask, np.array([True]), 0.999), [[IR, SR, IGNORE]])


def test_class_counts_shape_errors():
  labels = relabel(ATTENTION, MASK, SUCCESS, TAUS)
  with pytest.raises(ValueError, match="labels has shape"):
    class_counts(labels[0, 0], MASK)  # one bag's labels: not (..., N, L)
  with pytest.raises(ValueError, match=r"labels has shape \(3, 6, 5\), expected \(\.\.\., \(6, 6\)\)"):
    class_counts(labels[:, :, :5], MASK)


def test_flat_cut_off_is_relative_to_the_mean():
  # All-zero valid attention (mean 0, std 0): z = 0, not 0 / 0.
  np.testing.assert_array_equal(attention_zscore(np.zeros((1, 3), np.float32), np.ones((1, 3), bool)), [[0, 0, 0]])
  # A real spread of 2e-5 of the mean is kept (the cut-off is 1e-5 of the mean): z = -1 and +1.
  att = np.array([[0.5 - 1e-5, 0.5 + 1e-5]], np.float32)
  np.testing.assert_allclose(attention_zscore(att, np.ones((1, 2), bool)), [[-1.0, 1.0]], atol=0.02)


def test_nearest_z_index_takes_the_first_of_ties():
  assert nearest_z_index((1.5, 2.0, 2.5), 2.1) == 1
  assert nearest_z_index((1.5, 2.0, 2.5), 9.0) == 2
  assert nearest_z_index((1.0, 2.0), 1.5) == 0


def test_reachable_rule_labels_short_bags_and_leaves_long_ones_as_the_paper():
  # A 3-call bag with one call standing out reaches z = sqrt(2) = 1.414 at most: never above the
  # paper's 1.5, above the reachable threshold min(1.5, 0.9 * 1.414) = 1.27.
  att = jnp.array([[0.8, 0.1, 0.1, 0.0], [0.8, 0.1, 0.1, 0.0], [1 / 3, 1 / 3, 1 / 3, 0.0], [0.6, 0.4, 0.0, 0.0]])
  mask = jnp.array([[1, 1, 1, 0], [1, 1, 1, 0], [1, 1, 1, 0], [1, 1, 0, 0]], bool)
  success = jnp.array([True, False, True, True])
  paper = np.asarray(relabel(att, mask, success, 1.5))
  reach = np.asarray(relabel(att, mask, success, 1.5, rule="reachable", fraction=0.9))
  assert not np.isin(paper, (SR, FR)).any()
  np.testing.assert_array_equal(reach[0], [SR, IR, IR, IGNORE])
  np.testing.assert_array_equal(reach[1], [FR, IR, IR, IGNORE])
  np.testing.assert_array_equal(reach[2], [IR, IR, IR, IGNORE])  # flat attention: no label under any rule
  np.testing.assert_array_equal(reach[3], [SR, IR, IGNORE, IGNORE])  # z = +1 > 0.9 * 1
  # A 20-call bag: the threshold is the paper's wherever 1 + (z / 0.9) ** 2 <= 20 (z <= 3.92).
  att_long = jax.random.dirichlet(jax.random.key(0), jnp.ones(20) * 0.3, (64,))
  mask_long = jnp.ones((64, 20), bool)
  succ_long = jnp.arange(64) % 2 == 0
  z = jnp.array([1.0, 1.5, 2.0, 3.0])
  np.testing.assert_array_equal(relabel(att_long, mask_long, succ_long, z, rule="reachable"),
                                relabel(att_long, mask_long, succ_long, z))


def test_too_short_bags_under_each_rule():
  from ppguide_jax.mil.relabel import too_short_to_label
  mask = jnp.array([[1, 0, 0, 0, 0], [1, 1, 1, 0, 0], [1, 1, 1, 1, 1]], bool)
  z = jnp.array([1.0, 1.5, 2.0])
  # Paper: n <= 1 + z**2 (n = 3 at z 1.5 and 2; n = 5 at z 2: sqrt(4) = 2 is not above 2).
  np.testing.assert_array_equal(too_short_to_label(mask, z),
                                [[True, False, False], [True, True, False], [True, True, True]])
  # Reachable: only the single-call bag.
  np.testing.assert_array_equal(too_short_to_label(mask, z, rule="reachable"),
                                [[True, False, False]] * 3)
  with pytest.raises(ValueError, match="rule must be one of"):
    relabel(jnp.ones((1, 2)), jnp.ones((1, 2), bool), jnp.ones((1,), bool), 1.0, rule="topk")
  for bad in (1.0, 0.0, -0.5):  # both ends open: a fraction of 0 would set every threshold to 0
    with pytest.raises(ValueError, match=r"fraction must be in \(0, 1\)"):
      too_short_to_label(mask, z, rule="reachable", fraction=bad)
