cd /work/wt-speed
export PYTHONPATH=$PWD RAY_raylet_start_wait_time_s=120
ORBIT=/work/main/.venv/bin/orbit
ARGS="ablate --domain nav --scale tiny --only-seed 0 --only-seed 1 --variants directional,orbit,no_history_encoder,orbit_greedy --episodes 20 --offline-episodes 3 --threads 1"
uptime
echo "=== serial"; time $ORBIT $ARGS --out /tmp/demo/serial
echo "=== ray local"; time $ORBIT $ARGS --out /tmp/demo/ray --ray local
uptime
