"""Session 8 (docs/recipe.md): the final target actor against the final actor of every main run.

  python3 docs/recipe/target_actor.py runs/reproduce/runs 0 5 out.json

Runs `pireward eval --run DIR --target --json` and `pireward eval --run DIR --json` on each run
directory DIR = RUNS/<model>-<method>-seed<S> for S in [FIRST, LAST), checks the final actor's
reward against summary.json, writes the rows (model, method, seed, final, target, best reward,
final and target steady-state error) to OUT, and prints the selection rule's score for the final,
target and best policies (optima from runs/reproduce/optimal). PIREWARD overrides the binary.
"""
import json, os, statistics as st, subprocess, sys
BIN=os.environ.get('PIREWARD','target/release/pireward')
root=sys.argv[1]; seeds=range(int(sys.argv[2]), int(sys.argv[3]))
opt={}
for m in ['acc','lane']:
    for v in ['qua','abs']:
        opt[(m,v)]=json.load(open(f'runs/reproduce/optimal/{m}-{v}/metrics.json'))['episodic_reward']
rows=[]
for m in ['acc','lane']:
    for v in ['qua','pi1','pi2','abs','iasa']:
        for s in seeds:
            d=f'{root}/{m}-{v}-seed{s}'
            if not os.path.isdir(d): continue
            summ=json.load(open(d+'/summary.json'))
            t=json.loads(subprocess.check_output([BIN,'eval','--run',d,'--target','--json']))
            f=json.loads(subprocess.check_output([BIN,'eval','--run',d,'--json']))
            assert f['episodic_reward']==summ['episodic_reward'], d
            rows.append((m,v,s,summ['episodic_reward'],t['episodic_reward'],summ['best']['episodic_reward'],summ['steady_state_error'],t['steady_state_error']))
json.dump(rows, open(sys.argv[4],'w'))
def gap(m,v,J):
    o=opt[(m,'abs' if v=='abs' else 'qua')]; return (o-J)/abs(o)
for m in ['acc','lane']:
    print(f'== {m} seeds {seeds.start}-{seeds.stop-1}')
    for vs in (['qua','pi1','pi2','abs'],['qua','pi1','pi2','abs','iasa']):
        res={}
        for which,idx in (('final',3),('target',4),('best',5)):
            gaps=[st.median([gap(m,v,r[idx]) for r in rows if r[0]==m and r[1]==v]) for v in vs]
            res[which]=(gaps,st.median(gaps))
        print(' variants',len(vs), ' '.join(f"{w}: gaps {' / '.join(f'{g:.3f}' for g in res[w][0])} score {res[w][1]:.3f}" for w in res))
    for v in ['qua','pi1','pi2','abs','iasa']:
        r=[x for x in rows if x[0]==m and x[1]==v]
        if not r: continue
        print(f'  {v}: median final {st.median(x[3] for x in r):.3f} target {st.median(x[4] for x in r):.3f} best {st.median(x[5] for x in r):.3f}; target>final in {sum(x[4]>x[3] for x in r)}/{len(r)}; sse final {st.median(x[6] for x in r):.4f} target {st.median(x[7] for x in r):.4f}')
