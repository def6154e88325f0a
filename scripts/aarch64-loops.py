"""The innermost loops of one function in an aarch64 disassembly, counted by kind of instruction.

Usage: aarch64-linux-gnu-objdump -d --no-show-raw-insn -C <rlib or binary> > k.dis
       python3 scripts/aarch64-loops.py k.dis 'cstr_kernels::fast_math::softmax_numerators'
       python3 scripts/aarch64-loops.py k.dis 26801     # the function whose header is on line 26801

Every backward branch closes a loop [its target, the branch]; a loop with no other inside it is
innermost. For each one (4 instructions or more) it prints the address range, the instruction
count and the count by kind: `vec4s` (4 f32 lanes, `.4s`), `vec2d` (2 f64 lanes), `vec16b` (whole
register: `bsl`, `bic`, `mov`), `scalarFP`, `mem` (loads, stores), `other` (integer, branches);
then each mnemonic's count. Evidence of vectorisation, not of speed (docs/aarch64-evidence/).
"""
import re, sys, collections
dis, func = sys.argv[1], sys.argv[2]
lines = open(dis).read().split('\n')
start = int(func) - 1 if func.isdigit() else next(i for i, l in enumerate(lines) if l.endswith("<" + func + ">:"))
insns = []
for l in lines[start + 1:]:
    if l.strip() == '' or l.endswith('>:'):
        break
    m = re.match(r'\s*([0-9a-f]+):\s+(\S+)\s*(.*)', l)
    if m:
        insns.append((int(m.group(1), 16), m.group(2), m.group(3)))
addr_index = {a: i for i, (a, _, _) in enumerate(insns)}
loops = []
for i, (a, op, args) in enumerate(insns):
    if op.startswith('b') and op not in ('bl', 'blr', 'bic', 'bit', 'bif', 'bsl', 'br'):
        m = re.match(r'([0-9a-f]+) <', args)
        if m and int(m.group(1), 16) <= a and int(m.group(1), 16) in addr_index:
            loops.append((addr_index[int(m.group(1), 16)], i))
# innermost: no other loop strictly inside
inner = [l for l in loops if not any(o != l and l[0] <= o[0] and o[1] <= l[1] for o in loops)]
FP = ('fadd', 'fsub', 'fmul', 'fmla', 'fmls', 'fdiv', 'fsqrt', 'fmax', 'fmin', 'fmaxnm', 'fminnm', 'fcmgt', 'fcmge', 'fcmeq', 'fcvt', 'fabs', 'fneg', 'frint', 'fmaxnmv', 'fmaxv', 'faddp', 'fcvtl', 'fcvtl2', 'fcvtn', 'fcvtn2', 'fcmp', 'fccmp', 'fcsel')
for s, e in inner:
    body = insns[s:e + 1]
    kinds = collections.Counter()
    ops = collections.Counter()
    for _, op, args in body:
        if re.search(r'v\d+\.4s', args):
            kind = 'vec4s'
        elif re.search(r'v\d+\.2d', args):
            kind = 'vec2d'
        elif re.search(r'v\d+\.16b', args):
            kind = 'vec16b'
        elif op in FP or op.startswith('fcvt'):
            kind = 'scalarFP'
        elif op.startswith(('ld', 'st')):
            kind = 'mem'
        else:
            kind = 'other'
        kinds[kind] += 1
        ops[(kind, op)] += 1
    if len(body) < 4:
        continue
    print(f'loop {body[0][0]:#x}-{body[-1][0]:#x}: {len(body)} instructions: ' + ', '.join(f'{k} {v}' for k, v in sorted(kinds.items())))
    print('   ' + ', '.join(f'{op}{"."+k if k.startswith("vec") else ""} {n}' for (k, op), n in sorted(ops.items(), key=lambda x: -x[1])))
