#!/usr/bin/python3
"""Reference training loss (SPEC 5): cross-entropy (ignore 255) + w x Lovasz-softmax.

Lovasz-softmax (Berman et al., CVPR 2018) over the points with a valid label, classes present in
the ground truth only. Shapes: logits [P, C] (points flattened over the batch), labels [P] int64.
"""
import torch
import torch.nn.functional as F

IGNORE = 255


def lovasz_grad(fg_sorted):
    """Gradient of the Lovasz extension of the Jaccard loss w.r.t. sorted errors."""
    total = fg_sorted.sum()
    inter = total - fg_sorted.cumsum(0)
    union = total + (1.0 - fg_sorted).cumsum(0)
    jac = 1.0 - inter / union
    if fg_sorted.numel() > 1:
        jac = torch.cat((jac[:1], jac[1:] - jac[:-1]))
    return jac


def lovasz_softmax(probs, labels, ignore=IGNORE):
    """probs [P, C] (softmax output), labels [P]; mean over present classes."""
    valid = labels != ignore
    probs, labels = probs[valid], labels[valid]
    if probs.numel() == 0:
        return probs.sum() * 0.0
    losses = []
    for c in range(probs.shape[1]):
        fg = (labels == c).to(probs.dtype)
        if fg.sum() == 0:
            continue
        err = (fg - probs[:, c]).abs()
        err_sorted, perm = torch.sort(err, descending=True)
        losses.append(torch.dot(err_sorted, lovasz_grad(fg[perm])))
    return torch.stack(losses).mean()


def seg_loss(logits, labels, lovasz_weight=1.0, ignore=IGNORE):
    """logits [P, C], labels [P] -> CE + lovasz_weight * Lovasz-softmax (computed in fp32)."""
    logits = logits.float()
    ce = F.cross_entropy(logits, labels, ignore_index=ignore)
    return ce + lovasz_weight * lovasz_softmax(F.softmax(logits, dim=1), labels, ignore)
