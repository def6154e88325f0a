"""Innermost loops of one function in an aarch64 `objdump -d --no-show-raw-insn -C` listing.

A loop is a backward conditional branch inside the function; innermost means no other such
loop lies inside it. For each innermost loop holding an `fmla`/`fmls`, prints its instructions,
its fmla count, its loads, its FMA lanes (`.4s` and by-element `.s[i]` into a `.4s`
accumulator: 4; `.2s`: 2; scalar: 1) and lanes per instruction.

    python3 count_fmla.py LISTING 'FUNCTION NAME SUBSTRING'
"""
import re
import sys

dis, name = sys.argv[1], sys.argv[2]
lines=open(dis).read().split('\n')
start=None
for i,l in enumerate(lines):
    if l.endswith('>:') and name in l: start=i; print(l); break
ins=[]
for l in lines[start+1:]:
    if not l.strip(): break
    m=re.match(r'\s*([0-9a-f]+):\s+(\S+)\s*(.*)',l)
    if m: ins.append((int(m.group(1),16),m.group(2),m.group(3)))
addr={a:i for i,(a,_,_) in enumerate(ins)}
loops=[]
for i,(a,op,args) in enumerate(ins):
    if op.startswith('b') and op not in ('bl','blr','br'):
        m=re.search(r'\b([0-9a-f]+) <',args)
        if m:
            t=int(m.group(1),16)
            if t<=a and t in addr:
                loops.append((addr[t],i))
# innermost: no other loop strictly inside
inner=[l for l in loops if not any(o!=l and l[0]<=o[0] and o[1]<=l[1] for o in loops)]
for s,e in inner:
    body=ins[s:e+1]
    f=[x for x in body if x[1] in ('fmla','fmls')]
    if not f: continue
    lanes=sum(4 if '.4s' in x[2] else 2 if '.2s' in x[2] else 1 for x in f)
    loads=sum(1 for x in body if x[1].startswith('ld'))
    print(f"loop {body[0][0]:x}-{body[-1][0]:x}: {len(body)} instructions, {len(f)} fmla, {loads} loads, {lanes} FMA lanes, {lanes/len(body):.2f} FMAs/instruction")
