"""Session 8 (docs/recipe.md): the lane change's 10,000-update actor average on held-out seeds.

  python3 docs/recipe/actor_average_heldout.py runs/average/lane_1e-4/runs \
      runs/reproduce/ablations/main_recipe_20_seeds/runs 10 20

Reads summary.json of RUNS/lane-<method>-seed<S> (trained with train.actor_average_rate=1e-4)
for S in [FIRST, LAST), checks each params digest against the same run in MAIN (trained without
the average: training must be the same bits), and prints the selection rule's score (five
methods, then the four variants) for the final actor, the average and the best policy, and per
method the medians of reward and steady-state error.
"""
import json, os, statistics as st, sys
root=sys.argv[1]; main=sys.argv[2]; seeds=range(int(sys.argv[3]), int(sys.argv[4]))
opt={v: json.load(open(f'runs/reproduce/optimal/lane-{v}/metrics.json'))['episodic_reward'] for v in ['qua','abs']}
gap=lambda v,J: (opt['abs' if v=='abs' else 'qua']-J)/abs(opt['abs' if v=='abs' else 'qua'])
vs=['qua','pi1','pi2','abs','iasa']; rows={}
bad=0
for v in vs:
    for s in seeds:
        su=json.load(open(f'{root}/lane-{v}-seed{s}/summary.json'))
        ref=json.load(open(f'{main}/lane-{v}-seed{s}/summary.json'))
        if su['params_digest']!=ref['params_digest']: bad+=1
        rows.setdefault(v,[]).append((su['episodic_reward'],su['average']['episodic_reward'],su['best']['episodic_reward'],su['steady_state_error'],su['average']['steady_state_error']))
print('digest mismatches vs main:',bad)
for name,idx in (('final',0),('average',1),('best',2)):
    for sub in (vs, vs[:4]):
        g=[st.median(gap(v,r[idx]) for r in rows[v]) for v in sub]
        print(f'{name:8} {len(sub)} methods: gaps '+' / '.join(f'{x:.3f}' for x in g)+f'  score {st.median(g):.3f}')
for v in vs:
    r=rows[v]; print(f'  {v}: median final {st.median(x[0] for x in r):.3f} average {st.median(x[1] for x in r):.3f} best {st.median(x[2] for x in r):.3f}; sse final {st.median(x[3] for x in r):.4f} average {st.median(x[4] for x in r):.4f}; average better in {sum(x[1]>x[0] for x in r)}/{len(r)}')
