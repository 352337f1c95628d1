"""Training losses of 3DG-STFM: coarse focal, fine l2-with-std, MQD and attentive.

Shapes: B batch, L = h0*w0 and S = h1*w1 coarse cells, M fine matches.
Every loss returns a scalar tensor. A loss with nothing to average over returns an exact zero
that is still connected to its inputs (``0 * sum``), so every parameter gets a (zero) gradient
and DDP's all-reduce does not hang.

Where the released 3DG-STFM code departs from the paper we follow the paper; each function's
docstring says what was chosen and why.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor

_CONF_EPS = 1e-6  # LoFTR clamps the confidence to [1e-6, 1 - 1e-6] before the log
_MASK_VALUE = -1e9  # what the model writes into padded pairs of sim


def coarse_pair_weight(mask0: Tensor, mask1: Tensor) -> Tensor:
    """Pair weight from coarse validity masks.

    mask0: (B, h0, w0), mask1: (B, h1, w1) bool (False = padded cell).
    Returns (B, L, S) float, 1 where both cells are real.
    """
    return (mask0.flatten(1)[:, :, None] & mask1.flatten(1)[:, None, :]).float()


def _fp32(x: Tensor) -> Tensor:
    """Half-precision inputs (autocast) are promoted: 1 - 1e-6 rounds to 1 in bf16 (log(0)) and
    -1e9 overflows fp16."""
    return x.float() if x.dtype in (torch.float16, torch.bfloat16) else x


def _zero_like_graph(*tensors: Tensor) -> Tensor:
    """An exact 0 that depends on every input (DDP-safe empty loss)."""
    return sum((t.sum() * 0.0 for t in tensors), torch.zeros((), device=tensors[0].device))


def _weighted_mean(values: Tensor, weight: Tensor) -> Tensor:
    """sum(values * weight) / sum(weight); exactly 0 (graph kept) when the weights sum to 0.

    ``values * weight`` (not boolean indexing) keeps a static graph; values must be finite.
    """
    return (values * weight).sum() / weight.sum().clamp_min(1e-12)


def focal_coarse_loss(
    conf: Tensor,
    conf_gt: Tensor,
    alpha: float = 0.25,
    gamma: float = 2.0,
    sparse: bool = False,
    weight: Optional[Tensor] = None,
) -> Tensor:
    """Focal loss on the dual-softmax confidence matrix (paper eq. 1-2, LoFTR's implementation).

    conf: (B, L, S) in [0, 1]; conf_gt: (B, L, S), 1 = match, 0 = non-match; weight: (B, L, S)
    pair weight (``coarse_pair_weight``) or None.

    Positives: -alpha (1-p)^gamma log p. Negatives (dense only): -alpha p^gamma log(1-p) (alpha,
    not 1-alpha, on negatives, as the released code). p is clamped to [1e-6, 1-1e-6].
    Dense (``sparse=False``, the released ``_dense`` configs): mean over positives + mean over
    negatives, taken separately so the few positives are not drowned. Sparse: positives only.
    Means are WEIGHTED means (sum(w*l)/sum(w)): padded pairs neither contribute nor dilute the
    mean; LoFTR divides by the count including zero-weighted entries, which makes the loss depend
    on the amount of padding. No positive (or no negative) gives a zero term, not NaN.
    """
    p = _fp32(conf).clamp(_CONF_EPS, 1.0 - _CONF_EPS)
    pair_w = torch.ones_like(p) if weight is None else weight.to(p.dtype)
    pos_w = (conf_gt == 1).to(p.dtype) * pair_w
    loss_pos = -alpha * (1.0 - p).pow(gamma) * p.log()
    loss = _weighted_mean(loss_pos, pos_w)
    if not sparse:
        neg_w = (conf_gt == 0).to(p.dtype) * pair_w
        loss_neg = -alpha * p.pow(gamma) * (1.0 - p).log()
        loss = loss + _weighted_mean(loss_neg, neg_w)
    return loss


def correct_fine_mask(expec_f_gt: Tensor, correct_thr: float = 1.0) -> Tensor:
    """(M,) bool: the GT lies inside the window (L-inf < correct_thr) and is defined (not NaN).

    expec_f_gt: (M, 2) in normalised window coordinates (``supervision.fine_supervision``).
    """
    return torch.isfinite(expec_f_gt).all(-1) & (expec_f_gt.abs().amax(-1) < correct_thr)


def fine_l2_std_loss(expec_f: Tensor, expec_f_gt: Tensor, correct_thr: float = 1.0) -> Tensor:
    """Fine l2 weighted by inverse std (paper eq. 3, LoFTR's ``l2_with_std``).

    expec_f: (M, 3) = [dx, dy, std] predicted; expec_f_gt: (M, 2) target (NaN = undefined).
    Mean over correct matches of w * ||gt - mu||^2 with w = (1/std) / mean(1/std), the mean taken
    over ALL M matches (as LoFTR) and w DETACHED: otherwise the network could lower the loss by
    inflating its std. The paper writes 1/sigma^2; the released code (and we) use 1/std with
    std = sum of the two per-axis standard deviations. No correct match -> 0 with grad.
    """
    expec_f, expec_f_gt = _fp32(expec_f), _fp32(expec_f_gt)
    correct = correct_fine_mask(expec_f_gt, correct_thr)
    if not bool(correct.any()):
        return _zero_like_graph(expec_f)
    inverse_std = 1.0 / expec_f[:, 2].detach().clamp_min(1e-10)
    weight = inverse_std / inverse_std.mean()
    sq_error = (expec_f_gt[correct] - expec_f[correct, :2]).pow(2).sum(-1)
    return (sq_error * weight[correct]).mean()


def mqd_loss(
    sim_student: Tensor,
    sim_teacher: Tensor,
    conf_student: Tensor,
    conf_gt: Tensor,
    temperature: float = 2.0,
    alpha: float = 0.25,
    gamma: float = 2.0,
    weight: Optional[Tensor] = None,
) -> Tensor:
    """Mutual Query Divergence (paper eq. 4-5): distil the teacher's coarse query distributions.

    sim_student, sim_teacher: (B, L, S) similarity logits S_c (the teacher's may be unmasked);
    conf_student: (B, L, S) student dual-softmax confidence; conf_gt: (B, L, S) 1/0 GT;
    weight: (B, L, S) pair weight or None.

    For each direction, row-wise (each cell of image 0 queries image 1: softmax over dim 2) and
    column-wise (softmax over dim 1), p_S = softmax(sim_S / T), p_T = softmax(sim_T / T) and the
    elementwise term KD = T^2 * p_T (log p_T - log p_S), i.e. KL(teacher || student), T^2 keeping
    the gradient scale independent of T (Hinton et al.). It is focal-weighted with
    FL = alpha (1 - p_hat)^gamma, p_hat = conf on GT positives and 1 - conf on negatives (eq. 2);
    positives and negatives are averaged separately and summed (the balance of the focal loss);
    the two directions are averaged.

    Choices, on purpose:
    - The teacher is DETACHED (it is frozen; nothing may flow into it).
    - The focal weight uses the DETACHED student confidence: it is a weight; the released code
      leaves it attached, which lets the student lower the loss by moving its confidence instead
      of its distributions.
    - Negatives use the same KL as positives. The released code uses conf^gamma * (1 - KL) on
      negatives, whose minimisation pushes the KL UP at GT non-matches; the paper has no such
      term (eq. 4 is one focal-weighted KD sum).
    - T is a parameter (the released code hard-codes 2, the default here).
    - alpha is inside FL (as eq. 2), so lambda_2 = 4 of the paper corresponds to the released
      code's ``0.25 * 16``.
    - Padding: pairs with weight 0 are set to -1e9 in BOTH logits before the softmaxes, so the
      (unmasked) teacher and the (masked) student are normalised over the same real cells, and
      they are weighted out of the means. The released code applies no mask here.
    - Eq. 4 as printed reads -FL p_S log p_T (roles of S and T swapped w.r.t. the usual KD
      cross-entropy); we use KL(teacher || student), as the released code and the text describe
      (the student learns the teacher's distributions).

    Caveat of the paper's elementwise weighting (kept on purpose): because FL varies inside one
    softmax, the term is not a true divergence. It is 0 when student == teacher, but it can be
    negative, and over one row its minimiser is p_S proportional to FL * p_T rather than p_T:
    the weighting tilts the student towards the entries the focal weight emphasises. It is
    bounded below (the student part is a positively weighted cross-entropy).
    """
    sim_t = _fp32(sim_teacher.detach())
    sim_s = _fp32(sim_student)
    if weight is not None:
        padded = weight <= 0
        sim_t = sim_t.masked_fill(padded, _MASK_VALUE)
        sim_s = sim_s.masked_fill(padded, _MASK_VALUE)
    p = _fp32(conf_student.detach()).clamp(_CONF_EPS, 1.0 - _CONF_EPS)
    pair_w = torch.ones_like(p) if weight is None else weight.to(p.dtype)
    pos_w = (conf_gt == 1).to(p.dtype) * pair_w
    neg_w = (conf_gt == 0).to(p.dtype) * pair_w
    focal_pos = alpha * (1.0 - p).pow(gamma)
    focal_neg = alpha * p.pow(gamma)

    loss = sim_s.new_zeros(())
    for dim in (2, 1):
        log_p_s = F.log_softmax(sim_s / temperature, dim=dim)
        log_p_t = F.log_softmax(sim_t / temperature, dim=dim)
        kd = temperature**2 * log_p_t.exp() * (log_p_t - log_p_s)
        loss = loss + _weighted_mean(focal_pos * kd, pos_w) + _weighted_mean(focal_neg * kd, neg_w)
    return loss / 2.0


ATTENTION_WEIGHT_CAP = 10.0


def attentive_loss(
    expec_f_student: Tensor,
    expec_f_teacher: Tensor,
    expec_f_gt: Tensor,
    correct_thr: float = 1.0,
) -> Tensor:
    """Attentive fine distillation (paper eq. 7).

    expec_f_student, expec_f_teacher: (M, 3) = [dx, dy, std], the teacher evaluated at the
    student's coarse matches; expec_f_gt: (M, 2) GT (selects the correct matches, see
    ``correct_fine_mask``).

    Mean over correct matches of w * ||mu_s - mu_t||^2 / 2 with w proportional to 1 / sigma_t^2,
    mu_t and sigma_t DETACHED (teacher frozen; only the student's mean is pulled), sigma_t = teacher
    std (sum of the two per-axis stds, LoFTR's definition) clamped to >= 1e-3. Certain teacher
    predictions (small sigma_t) get the large weights, as the paper states.

    The weights are normalised to mean 1 over the batch, as LoFTR's fine loss normalises its inverse
    std: sigma in window units is often ~1e-2 for a trained teacher, and the raw 1 / (2 sigma^2) of eq. 7
    then made this term ~1e4 times the others (measured: 6.4e4 at the start of distillation), so that
    lambda_3 = 0.25 lost its meaning and the gradient clip swallowed every other loss. The relative
    attention between matches, which is what the paper motivates, is unchanged.

    Each weight is also capped at ATTENTION_WEIGHT_CAP times that of the median match (then all are
    renormalised to mean 1). Uncapped, one very certain
    teacher match (sigma_t at the 1e-3 floor among stds of ~0.1) took a weight near M, its gradient
    dominated the batch, the 0.5 gradient clip then shrank every other term, and a distillation run
    collapsed (measured here: gradient norm 30 -> 1.5e3 and the coarse loss back to its initial 3.45
    between steps 130 and 230, while the same run without this term converged).

    The released code computes ``(std1**2 + tmp) / 2. * std2**2``, which by Python precedence is
    ((sigma_s^2 + dmu^2) / 2) * sigma_t^2: with stds detached its gradient is an l2 pull weighted UP
    by the teacher's uncertainty, the opposite of the paper's intent. We follow the paper.
    No correct match -> 0 with grad.
    """
    expec_f_student, expec_f_teacher = _fp32(expec_f_student), _fp32(expec_f_teacher)
    correct = correct_fine_mask(_fp32(expec_f_gt), correct_thr)
    if not bool(correct.any()):
        return _zero_like_graph(expec_f_student)
    mu_s = expec_f_student[correct, :2]
    mu_t = expec_f_teacher[correct, :2].detach()
    sigma_t = expec_f_teacher[correct, 2].detach().clamp_min(1e-3)
    inverse_var = sigma_t.pow(-2)
    weight = (inverse_var / inverse_var.median()).clamp(max=ATTENTION_WEIGHT_CAP)
    weight = weight / weight.mean()
    return (weight * (mu_s - mu_t).pow(2).sum(-1) / 2.0).mean()


@dataclass(frozen=True)
class LossWeights:
    """lambda_0..3 of paper eq. 8-9 (coarse, fine, MQD, attentive)."""

    coarse: float = 0.25
    fine: float = 0.25
    mqd: float = 4.0
    attentive: float = 0.25

    @classmethod
    def indoor(cls) -> LossWeights:
        """ScanNet weights of the paper."""
        return cls()

    @classmethod
    def outdoor(cls) -> LossWeights:
        """MegaDepth weights of the paper (lambda_2 = 1)."""
        return cls(mqd=1.0)


@dataclass
class LossTerms:
    """The weighted total and the unweighted terms; mqd/attentive are None when not used."""

    total: Tensor
    coarse: Tensor
    fine: Tensor
    mqd: Optional[Tensor] = None
    attentive: Optional[Tensor] = None

    def as_floats(self) -> dict[str, float]:
        """Detached Python floats for logging, only for the terms that were computed."""
        terms = {"total": self.total, "coarse": self.coarse, "fine": self.fine, "mqd": self.mqd,
                 "attentive": self.attentive}
        return {name: float(value.detach()) for name, value in terms.items() if value is not None}


def teacher_loss(
    conf: Tensor,
    conf_gt: Tensor,
    expec_f: Tensor,
    expec_f_gt: Tensor,
    weights: LossWeights = LossWeights(),
    coarse_weight: Optional[Tensor] = None,
    sparse: bool = False,
    correct_thr: float = 1.0,
    alpha: float = 0.25,
    gamma: float = 2.0,
) -> LossTerms:
    """Paper eq. 8: lambda_0 L_c + lambda_1 L_f (also the student's loss without distillation).

    conf, conf_gt, coarse_weight: (B, L, S); expec_f: (M, 3); expec_f_gt: (M, 2).
    """
    coarse = focal_coarse_loss(conf, conf_gt, alpha, gamma, sparse, coarse_weight)
    fine = fine_l2_std_loss(expec_f, expec_f_gt, correct_thr)
    return LossTerms(total=weights.coarse * coarse + weights.fine * fine, coarse=coarse, fine=fine)


def student_loss(
    conf: Tensor,
    conf_gt: Tensor,
    expec_f: Tensor,
    expec_f_gt: Tensor,
    sim_student: Tensor,
    sim_teacher: Tensor,
    expec_f_teacher: Tensor,
    weights: LossWeights = LossWeights(),
    coarse_weight: Optional[Tensor] = None,
    use_mqd: bool = True,
    use_attentive: bool = True,
    temperature: float = 2.0,
    sparse: bool = False,
    correct_thr: float = 1.0,
    alpha: float = 0.25,
    gamma: float = 2.0,
) -> LossTerms:
    """Paper eq. 9: lambda_0 L_c + lambda_1 L_f + lambda_2 L_MQD + lambda_3 L_att.

    conf, conf_gt, sim_student, sim_teacher, coarse_weight: (B, L, S); expec_f, expec_f_teacher:
    (M, 3) at the same matches; expec_f_gt: (M, 2). ``use_mqd``/``use_attentive`` give the
    paper's ablation (unimodal / +MQD / +MQD+Att); a disabled term is None and not computed.
    """
    base = teacher_loss(conf, conf_gt, expec_f, expec_f_gt, weights, coarse_weight, sparse, correct_thr, alpha, gamma)
    total = base.total
    mqd: Optional[Tensor] = None
    attentive: Optional[Tensor] = None
    if use_mqd:
        mqd = mqd_loss(sim_student, sim_teacher, conf, conf_gt, temperature, alpha, gamma, coarse_weight)
        total = total + weights.mqd * mqd
    if use_attentive:
        attentive = attentive_loss(expec_f, expec_f_teacher, expec_f_gt, correct_thr)
        total = total + weights.attentive * attentive
    return LossTerms(total=total, coarse=base.coarse, fine=base.fine, mqd=mqd, attentive=attentive)
