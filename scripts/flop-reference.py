#!/usr/bin/env python3
"""An independent FLOP count of the CSTR forward pass, for the unit test of
`cstr_core::model::flops`: it pushes tensor shapes through the official module structure
(module/*.py) layer by layer and counts 2 FLOPs per multiply-add of every Conv2d,
ConvTranspose2d, Linear and batched matmul, the way a FLOP counter hooked on those ops does,
with the two departures `flops.rs` documents (position projections of the 2L-1 distinct rows;
the last layer only up to its left-update logits).

usage: scripts/flop-reference.py H W LAYERS   (prints one `stage flops` line per stage)
"""
import sys

C = 128


class Counter:
    def __init__(self):
        self.stage, self.flops = None, {}

    def add(self, n):
        self.flops[self.stage] = self.flops.get(self.stage, 0) + n

    def conv(self, x, cout, k, stride=1, pad=None, transposed=False):
        """x = (c, h, w); returns the output shape."""
        c, h, w = x
        if transposed:  # k3 s2 p0: every input pixel times every tap
            self.add(2 * c * cout * k * k * h * w)
            return (cout, (h - 1) * stride + k, (w - 1) * stride + k)
        pad = k // 2 if pad is None else pad
        oh, ow = (h + 2 * pad - k) // stride + 1, (w + 2 * pad - k) // stride + 1
        self.add(2 * c * cout * k * k * oh * ow)
        return (cout, oh, ow)

    def linear(self, tokens, cin, cout):
        self.add(2 * tokens * cin * cout)

    def bmm(self, batch, m, k, n):
        self.add(2 * batch * m * k * n)


def basic_block(n, x, cout, stride):
    y = n.conv(n.conv(x, cout, 3, stride), cout, 3)
    if stride != 1 or x[0] != cout:
        n.conv(x, cout, 1, stride, pad=0)
    return y


def backbone(n, img):
    x = img
    for cout, s in [(16, 2), (16, 1), (32, 1)]:
        x = n.conv(x, cout, 3, s)
    for cout in [64, 128]:
        x = basic_block(n, x, cout, 2)
        x = basic_block(n, x, cout, 1)
        x = basic_block(n, x, cout, 1)
        if cout == 64:
            quarter = x
    eighth = x
    for k in [16, 8, 4, 2]:
        n.conv((128, eighth[1] // k, eighth[2] // k), 32, 1, pad=0)
    h16, w16 = -(-img[1] // 16), -(-img[2] // 16)
    return quarter, eighth, (128, h16, w16)


def dense_block(n, x):
    c, h, w = x
    for _ in range(4):
        b = n.conv((c, h, w), 64, 1, pad=0)
        n.conv(b, 16, 3)
        c += 16
    return (c, h, w)


def tokenizer(n, quarter, eighth, sixteenth):
    x = dense_block(n, sixteenth)
    x = n.conv((64, x[1], x[2]), 64, 3, 2, transposed=True)
    x = dense_block(n, (64 + eighth[0], eighth[1], eighth[2]))
    x = n.conv((64, x[1], x[2]), 64, 3, 2, transposed=True)
    x = dense_block(n, (64 + quarter[0], quarter[1], quarter[2]))
    return (C, x[1], x[2])


def mha(n, batch, length, logits_only=False):
    """nn.MultiheadAttention-style relative attention over `batch` sequences of `length`."""
    tokens = batch * length
    n.linear(tokens, C, C)  # q
    n.linear(tokens, C, C)  # k
    if not logits_only:
        n.linear(tokens, C, C)  # v
    n.linear(2 * length - 1, C, 2 * C)  # q_r, k_r of the distinct encoding rows
    products = 3 if logits_only else 4  # q.k, q.k_r, k.q_r (, attn.v)
    for _ in range(products):
        n.bmm(batch, length, C, length)  # heads side by side: head_dim x heads = C
    if not logits_only:
        n.linear(tokens, C, C)  # out_proj


def transformer(n, h, w, layers):
    wc = w // 2
    for i in range(layers):
        n.stage = f"attention{i}"
        last = i == layers - 1
        mha(n, 2 * w, h)  # self_attn2: columns of both images
        mha(n, 2 * h, w)  # self_attn1: rows
        if not last:
            mha(n, 2 * wc, h)
            mha(n, 2 * h, wc)
        mha(n, h, w)  # cross_attn: right update
        mha(n, h, w, logits_only=last)  # left update
        if last:
            break
        mha(n, h, wc)
        mha(n, h, wc)
        n.stage = "fusion"
        n.conv((2 * C, 2 * h, w), C, 1, pad=0)
        n.conv((C, 2 * h, w), C, 3)


def main():
    H, W, L = map(int, sys.argv[1:4])
    n = Counter()
    n.stage = "backbone"
    feats = [backbone(n, (3, H, W)) for _ in range(2)]
    n.stage = "tokenizer"
    tokens = [tokenizer(n, *f) for f in feats]
    _, h4, w4 = tokens[0]
    transformer(n, h4, w4, L)
    n.stage = "upsampling"
    hid = n.conv(tokens[0], 2 * C, 3)
    n.conv(hid, 144, 1, pad=0)
    n.stage = "context"
    d = n.conv((4, H, W), 16, 3)
    for _ in range(8):
        n.conv(n.conv((17, H, W), 64, 3), 16, 3)
    n.conv(d, 1, 3)
    o = n.conv((4, H, W), 16, 3)
    for _ in range(3):
        o = n.conv(o, 16, 3)
    n.conv(o, 1, 3)
    for stage, f in n.flops.items():
        print(stage, f)
    print("total", sum(n.flops.values()))


main()
