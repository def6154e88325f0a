#!/usr/bin/env python3
"""Innermost loops of one function in an `aarch64-linux-gnu-objdump -d --no-show-raw-insn -C`
listing: each backward branch to an address inside the function closes a loop; a loop holding no
other loop is innermost. Prints, per innermost loop with an fmla/fmadd, its instructions, its fmla
(how many by element), the FMA lanes (.4s = 4) and lanes per instruction; `-v` lists the body.
Usage: winograd-loops.py LISTING 'SYMBOL SUBSTRING' [-v]"""
import re, sys
listing, name = sys.argv[1], sys.argv[2]
lines = open(listing).read().split('\n')
start = next(i for i, l in enumerate(lines) if l.endswith('>:') and name in l)
insns = []
for l in lines[start + 1:]:
    if l.endswith('>:'):
        break
    m = re.match(r'\s*([0-9a-f]+):\s+(\S+)\s*(.*)', l)
    if m:
        insns.append((int(m.group(1), 16), m.group(2), m.group(3)))
addr = {a: i for i, (a, _, _) in enumerate(insns)}
loops = []
for i, (a, op, args) in enumerate(insns):
    if op.startswith('b') and not op.startswith('bl') and op not in ('br',) or op in ('cbnz', 'cbz', 'tbnz', 'tbz'):
        t = re.search(r'\b([0-9a-f]+) <', args)
        if t and int(t.group(1), 16) <= a and int(t.group(1), 16) in addr:
            loops.append((addr[int(t.group(1), 16)], i))
inner = [(s, e) for s, e in loops if not any(s <= s2 and e2 <= e and (s2, e2) != (s, e) for s2, e2 in loops)]
for s, e in inner:
    body = insns[s:e + 1]
    fmla = [x for x in body if x[1] in ('fmla', 'fmadd')]
    if not fmla:
        continue
    lanes = sum(4 if '.4s' in x[2] else (2 if '.2s' in x[2] else 1) for x in fmla)
    byidx = sum(1 for x in fmla if '[' in x[2])
    print(f"loop {body[0][0]:#x}..{body[-1][0]:#x}: {len(body)} instructions, {len(fmla)} fmla "
          f"({byidx} by element), {lanes} FMA lanes, {lanes/len(body):.2f} FMAs/instruction")
    if '-v' in sys.argv:
        for x in body:
            print(f"    {x[0]:x}: {x[1]} {x[2]}")
