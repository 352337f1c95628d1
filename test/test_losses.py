"""Each loss against arithmetic written out by hand on tiny tensors, plus gradient routing."""
from __future__ import annotations

import math

import pytest
import torch

from stfm_core.losses import (
    LossTerms,
    LossWeights,
    attentive_loss,
    coarse_pair_weight,
    fine_l2_std_loss,
    focal_coarse_loss,
    mqd_loss,
    student_loss,
    teacher_loss,
)

A, G = 0.25, 2.0  # focal alpha, gamma


def t(values: list, grad: bool = False) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64, requires_grad=grad)


def close(x: torch.Tensor | float, expected: float, tol: float = 1e-9) -> None:
    x = float(x.detach()) if isinstance(x, torch.Tensor) else x
    assert abs(x - expected) <= tol * max(1.0, abs(expected)), (x, expected)


# conf (1, 2, 2) with GT matches on the diagonal
CONF = [[[0.6, 0.1], [0.2, 0.7]]]
EYE = [[[1.0, 0.0], [0.0, 1.0]]]


def focal_pos(p: float) -> float:
    return -A * (1 - p) ** G * math.log(p)


def focal_neg(p: float) -> float:
    return -A * p**G * math.log(1 - p)


# -------------------------------------------------------------------------------- coarse focal
def test_focal_dense_by_hand() -> None:
    pos = (-0.25 * 0.4**2 * math.log(0.6) + -0.25 * 0.3**2 * math.log(0.7)) / 2
    neg = (-0.25 * 0.1**2 * math.log(0.9) + -0.25 * 0.2**2 * math.log(0.8)) / 2
    close(focal_coarse_loss(t(CONF), t(EYE)), pos + neg)
    close(focal_coarse_loss(t(CONF), t(EYE), sparse=True), pos)
    assert pos + neg > pos  # dense and sparse differ by the negative term


def test_focal_sparse_ignores_negatives_dense_pushes_them_down() -> None:
    conf = t(CONF, grad=True)
    focal_coarse_loss(conf, t(EYE), sparse=True).backward()
    assert conf.grad[0, 0, 1] == 0 and conf.grad[0, 1, 0] == 0 and conf.grad[0, 0, 0] < 0
    conf = t(CONF, grad=True)
    focal_coarse_loss(conf, t(EYE)).backward()
    assert conf.grad[0, 0, 1] > 0 and conf.grad[0, 1, 0] > 0 and conf.grad[0, 0, 0] < 0


def test_focal_padding_weight() -> None:
    mask0 = torch.tensor([[[True, False]]])  # (B, h0=1, w0=2): cell 1 of image 0 is padding
    mask1 = torch.tensor([[[True, True]]])
    weight = coarse_pair_weight(mask0, mask1)
    assert weight.tolist() == [[[1.0, 1.0], [0.0, 0.0]]]
    # Remaining: positive (0,0) p=0.6, negative (0,1) p=0.1; the padded row neither counts nor dilutes.
    conf = t(CONF, grad=True)
    loss = focal_coarse_loss(conf, t(EYE), weight=weight.double())
    close(loss, focal_pos(0.6) + focal_neg(0.1))
    loss.backward()
    assert (conf.grad[0, 1] == 0).all() and (conf.grad[0, 0] != 0).all()


def test_focal_corner_cases() -> None:
    # No positive: only the negative mean; no negative: only the positive mean; never NaN.
    none = t([[[0.0, 0.0], [0.0, 0.0]]])
    close(focal_coarse_loss(t(CONF), none), (focal_neg(0.6) + focal_neg(0.1) + focal_neg(0.2) + focal_neg(0.7)) / 4)
    conf = t(CONF, grad=True)
    sparse_empty = focal_coarse_loss(conf, none, sparse=True)
    assert float(sparse_empty.detach()) == 0.0
    sparse_empty.backward()  # still part of the graph
    assert (conf.grad == 0).all()
    allpos = t([[[1.0, 1.0], [1.0, 1.0]]])
    close(focal_coarse_loss(t(CONF), allpos), (focal_pos(0.6) + focal_pos(0.1) + focal_pos(0.2) + focal_pos(0.7)) / 4)
    # p = 0 on a positive is clamped to 1e-6: finite.
    close(focal_coarse_loss(t([[[0.0]]]), t([[[1.0]]])), -A * (1 - 1e-6) ** 2 * math.log(1e-6))


# -------------------------------------------------------------------------------- fine l2 with std
EXPEC_F = [[0.1, 0.2, 0.5], [0.3, -0.1, 1.0], [0.0, 0.0, 2.0]]
EXPEC_F_GT = [[0.2, 0.0], [0.5, 0.5], [1.5, 0.0]]  # third is outside the window (L-inf 1.5)


def test_fine_l2_std_by_hand() -> None:
    # inverse stds 2, 1, 0.5 -> mean 7/6 over ALL three -> weights 12/7, 6/7, 3/7
    # squared errors of the two correct ones: 0.1^2 + 0.2^2 = 0.05, 0.2^2 + 0.6^2 = 0.40
    expected = (0.05 * 12 / 7 + 0.40 * 6 / 7) / 2
    close(fine_l2_std_loss(t(EXPEC_F), t(EXPEC_F_GT)), expected)
    close(expected, 3 / 14)
    # correct_thr moves the cut: with 2.0 the third match counts too (error 1.5^2, weight 3/7).
    close(fine_l2_std_loss(t(EXPEC_F), t(EXPEC_F_GT), correct_thr=2.0),
          (0.05 * 12 / 7 + 0.40 * 6 / 7 + 2.25 * 3 / 7) / 3)


def test_fine_l2_std_gradients_skip_std_and_incorrect() -> None:
    expec_f = t(EXPEC_F, grad=True)
    fine_l2_std_loss(expec_f, t(EXPEC_F_GT)).backward()
    assert (expec_f.grad[:, 2] == 0).all()  # std only weights: detached
    assert (expec_f.grad[2] == 0).all()  # not a correct match
    # d/d mu of w (gt - mu)^2 / 2 = -w (gt - mu): row 0: -(12/7) * (0.1, -0.2)
    torch.testing.assert_close(expec_f.grad[0, :2], t([-12 / 7 * 0.1, 12 / 7 * 0.2]))


def test_fine_l2_std_nan_targets_and_empty() -> None:
    gt_nan = t([[float("nan"), float("nan")], [0.5, 0.5], [1.5, 0.0]])
    loss = fine_l2_std_loss(t(EXPEC_F), gt_nan)
    close(loss, 0.40 * 6 / 7)  # NaN target = undefined, not a correct match
    expec_f = t(EXPEC_F, grad=True)
    empty = fine_l2_std_loss(expec_f, t([[1.0, 0.0], [0.0, -3.0], [float("nan"), 0.0]]))
    assert float(empty.detach()) == 0.0
    empty.backward()
    assert (expec_f.grad == 0).all()
    nothing = torch.zeros(0, 3, requires_grad=True)
    assert float(fine_l2_std_loss(nothing, torch.zeros(0, 2)).detach()) == 0.0


# -------------------------------------------------------------------------------- MQD
SIM_S = [[[1.0, 0.0], [0.5, 2.0]]]
SIM_T = [[[2.0, -1.0], [0.0, 1.0]]]
CONF_S = [[[0.5, 0.1], [0.2, 0.6]]]


def softmax_pair(a: float, b: float) -> tuple[float, float]:
    ea, eb = math.exp(a), math.exp(b)
    return ea / (ea + eb), eb / (ea + eb)


def mqd_by_hand(temp: float, pair_mask: list[list[int]] | None = None) -> float:
    """Arithmetic of mqd_loss on the 2x2 example, spelled out."""
    s, tt, c = SIM_S[0], SIM_T[0], CONF_S[0]
    m = pair_mask or [[1, 1], [1, 1]]
    # row-wise: cell i of image 0 queries image 1 (softmax over j)
    ps_row = [softmax_pair(s[i][0] / temp, s[i][1] / temp) for i in range(2)]
    pt_row = [softmax_pair(tt[i][0] / temp, tt[i][1] / temp) for i in range(2)]
    # column-wise: cell j of image 1 queries image 0 (softmax over i)
    ps_col = [softmax_pair(s[0][j] / temp, s[1][j] / temp) for j in range(2)]
    pt_col = [softmax_pair(tt[0][j] / temp, tt[1][j] / temp) for j in range(2)]

    def kd(pt: float, ps: float) -> float:
        return temp**2 * pt * (math.log(pt) - math.log(ps))

    kd_row = [[kd(pt_row[i][j], ps_row[i][j]) for j in range(2)] for i in range(2)]
    kd_col = [[kd(pt_col[j][i], ps_col[j][i]) for j in range(2)] for i in range(2)]
    fl_pos = [[A * (1 - c[i][j]) ** G for j in range(2)] for i in range(2)]
    fl_neg = [[A * c[i][j] ** G for j in range(2)] for i in range(2)]

    def direction(kd_m: list[list[float]]) -> float:
        pos = [(i, j) for i in range(2) for j in range(2) if i == j and m[i][j]]
        neg = [(i, j) for i in range(2) for j in range(2) if i != j and m[i][j]]
        pos_mean = sum(fl_pos[i][j] * kd_m[i][j] for i, j in pos) / len(pos)
        neg_mean = sum(fl_neg[i][j] * kd_m[i][j] for i, j in neg) / len(neg)
        return pos_mean + neg_mean

    return (direction(kd_row) + direction(kd_col)) / 2


@pytest.mark.parametrize("temperature", [1.0, 2.0, 4.0])
def test_mqd_by_hand(temperature: float) -> None:
    loss = mqd_loss(t(SIM_S), t(SIM_T), t(CONF_S), t(EYE), temperature=temperature)
    close(loss, mqd_by_hand(temperature))


def test_mqd_temperature_matters() -> None:
    assert abs(mqd_by_hand(1.0) - mqd_by_hand(2.0)) > 1e-3


def test_mqd_gradient_routing() -> None:
    sim_s, sim_t, conf = t(SIM_S, grad=True), t(SIM_T, grad=True), t(CONF_S, grad=True)
    mqd_loss(sim_s, sim_t, conf, t(EYE)).backward()
    assert sim_t.grad is None  # teacher: no gradient
    assert conf.grad is None  # focal weight: a weight, detached
    assert sim_s.grad is not None and sim_s.grad.abs().sum() > 0


def test_mqd_zero_when_student_equals_teacher() -> None:
    torch.manual_seed(0)
    sim = torch.randn(2, 6, 5, dtype=torch.float64) * 3
    conf = torch.softmax(sim, 1) * torch.softmax(sim, 2)
    gt = torch.zeros_like(sim)
    gt[0, 1, 2] = gt[1, 4, 0] = 1.0
    assert abs(float(mqd_loss(sim, sim.clone(), conf, gt))) < 1e-12
    # Elementwise focal weights make the term not a true divergence (it can be negative), so only
    # check that a different teacher gives a clearly non-zero loss.
    assert abs(float(mqd_loss(sim, sim.flip(-1), conf, gt))) > 1e-3


def test_mqd_padding_masks_student_and_unmasked_teacher_alike() -> None:
    torch.manual_seed(1)
    sim = torch.randn(1, 4, 6, dtype=torch.float64)
    mask0 = torch.tensor([[[True, True], [True, False]]])  # (1, 2, 2) -> L = 4
    mask1 = torch.tensor([[[True, True, False], [True, True, False]]])  # (1, 2, 3) -> S = 6
    weight = coarse_pair_weight(mask0, mask1).double()
    sim_student = sim.masked_fill(weight == 0, -1e9)  # as the model stores it
    conf = torch.softmax(sim_student, 1) * torch.softmax(sim_student, 2)
    gt = torch.zeros_like(sim)
    gt[0, 0, 0] = 1.0
    # Same logits on the real cells, teacher unmasked: nothing to distil.
    assert abs(float(mqd_loss(sim_student, sim, conf, gt, weight=weight))) < 1e-12
    # Without the weight the teacher's softmax also spreads over the padded cells: a spurious signal.
    assert abs(float(mqd_loss(sim_student, sim, conf, gt))) > 1e-3


def test_mqd_padding_by_hand() -> None:
    # Padding cell 1 of image 1 (column j=1): each row query sees one real cell only, and the
    # column-wise query of column 0 is unaffected. Remaining pairs: (0,0) pos, (1,0) neg.
    weight = coarse_pair_weight(torch.tensor([[[True, True]]]), torch.tensor([[[True, False]]])).double()
    loss = mqd_loss(t(SIM_S), t(SIM_T), t(CONF_S), t(EYE), weight=weight)
    temp = 2.0
    # row-wise: a single real cell per row -> p_S = p_T = 1 -> KD 0
    ps_col0 = softmax_pair(SIM_S[0][0][0] / temp, SIM_S[0][1][0] / temp)
    pt_col0 = softmax_pair(SIM_T[0][0][0] / temp, SIM_T[0][1][0] / temp)
    kd00 = temp**2 * pt_col0[0] * (math.log(pt_col0[0]) - math.log(ps_col0[0]))
    kd10 = temp**2 * pt_col0[1] * (math.log(pt_col0[1]) - math.log(ps_col0[1]))
    col = A * (1 - 0.5) ** G * kd00 + A * 0.2**G * kd10
    close(loss, (0.0 + col) / 2, tol=1e-7)


# -------------------------------------------------------------------------------- attentive
STUDENT_F = [[0.1, 0.2, 0.3], [0.5, 0.5, 0.9], [0.0, 0.0, 0.1]]
TEACHER_F = [[0.2, 0.0, 0.5], [0.4, 0.7, 0.4], [0.9, 0.9, 1.0]]
ATT_GT = [[0.1, 0.1], [0.5, 0.6], [2.0, 0.0]]  # third not correct


def test_attentive_by_hand() -> None:
    # row 0: |dmu|^2 = 0.1^2 + 0.2^2 = 0.05, sigma_t = 0.5 -> 1/sigma^2 = 4
    # row 1: |dmu|^2 = 0.1^2 + 0.2^2 = 0.05, sigma_t = 0.4 -> 1/sigma^2 = 6.25; mean 5.125
    teacher = [row[:] for row in TEACHER_F]
    teacher[1][:2] = [0.8, 0.9]  # row 1: |dmu|^2 = 0.3^2 + 0.4^2 = 0.25
    w0, w1 = 4 / 5.125, 6.25 / 5.125
    close(attentive_loss(t(STUDENT_F), t(teacher), t(ATT_GT)), (w0 * 0.05 / 2 + w1 * 0.25 / 2) / 2)


def test_attentive_clamps_teacher_std() -> None:
    teacher = [row[:] for row in TEACHER_F]
    teacher[1][2] = 1e-5  # a very peaked teacher heatmap counts as sigma_t = 1e-3
    teacher[1][:2] = [0.8, 0.9]
    # 1/sigma^2 = (4, 1e6); relative to the (lower) median 4: (1, 2.5e5) -> capped (1, 10) -> mean 1: /5.5
    w0, w1 = 1 / 5.5, 10 / 5.5
    close(attentive_loss(t(STUDENT_F), t(teacher), t(ATT_GT)), (w0 * 0.05 / 2 + w1 * 0.25 / 2) / 2)


def test_attentive_gradient_routing() -> None:
    student, teacher = t(STUDENT_F, grad=True), t(TEACHER_F, grad=True)
    attentive_loss(student, teacher, t(ATT_GT)).backward()
    assert teacher.grad is None
    assert (student.grad[:, 2] == 0).all()  # the student's std is not in the loss
    assert (student.grad[2] == 0).all()  # not a correct match
    # d/d mu_s = w (mu_s - mu_t) / n_correct, w0 = 4 / 5.125: row 0 -> w0 * (-0.1, 0.2) / 2
    torch.testing.assert_close(student.grad[0, :2], t([-0.1, 0.2]) * (4 / 5.125) / 2)


def test_attentive_zero_cases() -> None:
    same = [row[:2] + [0.7] for row in TEACHER_F]
    assert float(attentive_loss(t(same), t(TEACHER_F), t(ATT_GT))) == 0.0  # mu_s == mu_t, any std
    student = t(STUDENT_F, grad=True)
    empty = attentive_loss(student, t(TEACHER_F), t([[3.0, 0.0], [0.0, 1.0], [float("nan"), 0.0]]))
    assert float(empty.detach()) == 0.0
    empty.backward()
    assert (student.grad == 0).all()


# -------------------------------------------------------------------------------- totals
def test_loss_weights_presets() -> None:
    assert LossWeights.indoor() == LossWeights(coarse=0.25, fine=0.25, mqd=4.0, attentive=0.25)
    assert LossWeights.outdoor() == LossWeights(coarse=0.25, fine=0.25, mqd=1.0, attentive=0.25)


def student_inputs(grad: bool = True) -> dict[str, torch.Tensor]:
    return dict(
        conf=t(CONF_S, grad=grad), conf_gt=t(EYE), expec_f=t(STUDENT_F, grad=grad), expec_f_gt=t(ATT_GT),
        sim_student=t(SIM_S, grad=grad), sim_teacher=t(SIM_T, grad=grad), expec_f_teacher=t(TEACHER_F, grad=grad),
    )


@pytest.mark.parametrize("use_mqd, use_attentive", [(False, False), (True, False), (True, True)])
def test_student_loss_ablations_combine_terms(use_mqd: bool, use_attentive: bool) -> None:
    x = student_inputs()
    w = LossWeights(coarse=0.5, fine=2.0, mqd=3.0, attentive=7.0)
    terms = student_loss(**x, weights=w, use_mqd=use_mqd, use_attentive=use_attentive)
    coarse = focal_coarse_loss(x["conf"], x["conf_gt"])
    fine = fine_l2_std_loss(x["expec_f"], x["expec_f_gt"])
    mqd = mqd_loss(x["sim_student"], x["sim_teacher"], x["conf"], x["conf_gt"])
    att = attentive_loss(x["expec_f"], x["expec_f_teacher"], x["expec_f_gt"])
    expected = 0.5 * coarse + 2.0 * fine + use_mqd * 3.0 * mqd + use_attentive * 7.0 * att
    close(terms.total, float(expected.detach()))
    assert (terms.mqd is not None) == use_mqd and (terms.attentive is not None) == use_attentive
    logged = terms.as_floats()
    assert set(logged) == {"total", "coarse", "fine"} | ({"mqd"} if use_mqd else set()) | (
        {"attentive"} if use_attentive else set()
    )
    assert all(isinstance(v, float) for v in logged.values())
    terms.total.backward()
    assert x["sim_teacher"].grad is None and x["expec_f_teacher"].grad is None  # teacher frozen
    assert (x["expec_f"].grad[:, 2] == 0).all()  # sigma terms detached
    assert x["sim_student"].grad is None if not use_mqd else x["sim_student"].grad.abs().sum() > 0


def test_teacher_loss_is_student_without_distillation() -> None:
    x = student_inputs(grad=False)
    teacher = teacher_loss(x["conf"], x["conf_gt"], x["expec_f"], x["expec_f_gt"])
    student = student_loss(**x, use_mqd=False, use_attentive=False)
    assert isinstance(teacher, LossTerms) and teacher.mqd is None and teacher.attentive is None
    close(teacher.total, float(student.total))
    close(teacher.total, 0.25 * float(teacher.coarse) + 0.25 * float(teacher.fine))


def test_half_precision_inputs_are_promoted() -> None:
    """In bf16, 1 - 1e-6 == 1, so log(1 - p) of a confident negative would be -inf."""
    wrong = [[[0.0, 1.0], [1.0, 0.0]]]  # every prediction on a non-match
    loss = focal_coarse_loss(torch.tensor(wrong, dtype=torch.bfloat16), t(EYE))
    assert torch.isfinite(loss)
    close(loss, float(focal_coarse_loss(t(wrong), t(EYE))), tol=1e-3)  # fp32 vs fp64 clamp


def test_attentive_caps_the_weight_of_one_very_certain_match() -> None:
    from stfm_core.losses import ATTENTION_WEIGHT_CAP
    n = 100
    student = torch.zeros(n, 3)
    student[:, 0] = 0.1  # every match is 0.1 off the teacher in x
    teacher = torch.zeros(n, 3)
    teacher[:, 2] = 0.1
    teacher[0, 2] = 1e-3  # one peaked teacher heatmap: uncapped it would take 99% of the total weight
    gt = torch.zeros(n, 2)
    student.requires_grad_(True)
    attentive_loss(student, teacher, gt).backward()
    grads = student.grad[:, 0]
    assert float(grads[0] / grads[1]) == pytest.approx(ATTENTION_WEIGHT_CAP)  # not 1e4, the 1/sigma^2 ratio
