"""Session 21's f per variant (docs/recipe.md "Session 21"; session 22 added two rows): the share of a longer budget's gain in
median final base episodic reward that more updates per environment step recover on the same data,
f = (J_more_updates - J_1x) / (J_equal_updates - J_1x), over seeds 0-9; shown only where the longer
budget moved the median by more than 10 % of |J_1x|. Run from anywhere: python3 equal_updates.py"""
import csv
import os
import statistics as st

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.dirname(HERE)
ABLATIONS = list(csv.DictReader(open(os.path.join(HERE, 'ablations.csv'))))


def row(env, option, method):
    """(median reward, median sse) of one ablation row of this report, or None if not run."""
    for r in ABLATIONS:
        if (r['env'], r['option'], r['method']) == (env, option, method):
            return float(r['reward_median']), float(r['sse_median'])
    return None


def committed(table, env, method):
    """The same medians over seeds 0-9 of a committed results table."""
    rows = [r for r in csv.DictReader(open(os.path.join(RESULTS, table)))
            if (r['env'], r['method']) == (env, method) and r['seed'] != '' and int(r['seed']) < 10]
    assert len(rows) == 10, (table, method, len(rows))
    return (st.median(float(r['final_episodic_reward']) for r in rows),
            st.median(float(r['final_steady_state_error']) for r in rows))


CELLS = [('acc', 'acc_utd_4', 'acc_320k_30_seeds/table.csv', '4x budget (320,000)'),
         ('lane', 'lane_utd_4', 'lane_200k_70_seeds/table.csv', '4x budget (200,000)'),
         ('acc', 'acc_utd_2', 'acc_160k_30_seeds/table.csv', '2x budget (160,000)'),
         # session 22, part 3: 4 updates a step at a quarter of both learning rates
         ('lane', 'lane_utd_4_lr_quarter', 'lane_200k_70_seeds/table.csv', '4x budget (200,000)'),
         # session 22, part 4: the same on ACC
         ('acc', 'acc_utd_4_lr_quarter', 'acc_320k_30_seeds/table.csv', '4x budget (320,000)')]
for env, option, table, name in CELLS:
    print(f'== {env}: {option} against the {name}, seeds 0-9')
    for m in ['qua', 'pi1', 'pi2', 'abs']:
        one, more, equal = row(env, 'main runs', m), row(env, option, m), committed(table, env, m)
        if more is None:
            print(f'{m:4s} not run')
            continue
        gain = equal[0] - one[0]
        f = f'{(more[0] - one[0]) / gain:.2f}' if abs(gain) > 0.1 * abs(one[0]) else 'n/a (gain <= 10 %)'
        print(f'{m:4s} reward 1x {one[0]:9.3f}  more updates {more[0]:9.3f}  equal updates {equal[0]:9.3f}  f {f:18s}'
              f'  sse 1x {one[1]:.3g}, more updates {more[1]:.3g}, equal updates {equal[1]:.3g}')
