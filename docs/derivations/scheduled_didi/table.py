"""Print the 5d table rows from out/design_iiwa_*.json."""
import glob, json
for f in sorted(glob.glob(__import__('os').path.join(__import__('os').path.dirname(__file__), 'out', 'design_iiwa_*.json'))):
    d = json.load(open(f))
    var = 'A' if f.endswith('_cA.json') else 'M'
    for k in ('scalar', 'scheduled'):
        c = d[k]['cert']
        name = k if k == 'scalar' else f'scheduled (c_{var})'
        print(f"| {name}, drag cap {d['drag_cap']} | {d['vbar']:.4g} | {c['kappa']:.4g} | {c['omega']:.4g} | {c['p_prime']:.4g} | {c['r_A']:.4g} | {c['sampled']:.4f} | {c['drag']:.4g} |")
