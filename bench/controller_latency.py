"""In-process decision latency of the aif (fake predictor) and mpc controllers: python bench/controller_latency.py"""
import time, numpy as np, sys
from networks.geometry import parking_lot
from controllers.testing import make_observation, parked_cars, GoalSeekingPredictor
from controllers.aif import AIFController, AIFConfig
from controllers.mpc import MPPIController, MPCConfig
from cosim.dynamics import make_state, VehicleParams
lot = parking_lot("p", 5); p = VehicleParams(); sp = lot.spots
obs = make_observation(lot, make_state(4.0, 9.5, 1.0, 0.0), sp[1], parked_cars([sp[0], sp[2], sp[6], sp[7], sp[8]], p), 0, 0.1, p)
def lat(c, n=200):
    c.reset(obs)
    for _ in range(10): c.act(obs)
    ts=[]
    for _ in range(n):
        t=time.perf_counter(); c.act(obs); ts.append((time.perf_counter()-t)*1e3)
    return "p50 %.2f p99 %.2f min %.2f" % (np.median(ts), np.percentile(ts, 99), min(ts))
for T in (20,):
    for K, L in ((48, 40),):
        print("aif", T, K, L, lat(AIFController(0, GoalSeekingPredictor(), AIFConfig(horizon=T, n_prior=K, n_local=L))))
print("mpc", lat(MPPIController(0)))
