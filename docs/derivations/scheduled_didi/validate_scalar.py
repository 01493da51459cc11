"""Cross-check sched.certify(sched=False) against the shipped designs' certificates (teleop design JSON)."""
import json, sys
sys.path.insert(0, __import__('os').path.dirname(__import__('os').path.abspath(__file__)))
import sched
for f in ['out/scalar_design_iiwa.json', 'out/scalar_design_iiwa_v1.json', 'out/scalar_design_iiwa_v3.json']:
    d = json.load(open(f)); gg = d['gains']
    g = dict(sigma=gg['sigma'], sigmah=gg['sigma_hat'], P=gg['P'], Ph=gg['P_hat'], D=gg['D'], Kh=gg['K_hat'],
             Mh=gg['M_hat'], Q=gg['Q'], gamma=gg['gamma'], mu=gg['mu'], nu=gg['nu'], zeta=gg['zeta'],
             omega=gg['omega'], psi=gg['psi'], Dh=gg['D_hat'])
    c = d['constants']; con = dict(lam1=c['lambda1'], lam2=c['lambda2'], c=c['c'])
    r = sched.certify(g, con, d['dbar_s'], d['tau2'], 1 / d['rate_hz'], d['qdot_max_rad_s'], sched=False)
    print(f, 'mine: kappa %.6g r_A %.6g S %.6f feas %s drag %.4g' % (r['kappa'], r['r_A'], r['sampled'], r['feasible'], r['drag']),
          '| teleop: kappa %.6g r_A %.6g S %.6f' % (d['kappa'], d['r_A'], d['sampled']['master']['value']))
