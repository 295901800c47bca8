# The run: its config file (mounted at /etc/bpp/run.yaml) and the environment of every role.
# Any config field can be set here as BPP_<SECTION>__<FIELD> (BPP_SAC__BATCH_SIZE: "64").
apiVersion: v1
kind: ConfigMap
metadata:
  name: bpp-env
data:
  BPP_CONFIG: /etc/bpp/run.yaml
  BPP_RUN_ID: wahba-sac-bpp
  BPP_OUTPUT_DIR: /runs
  BPP_PROGRESS: "false"
  # Every pod is a Zenoh client of the router Service, over TCP. Multicast scouting is off:
  # it does not cross nodes.
  BPP_TRANSPORT__MODE: client
  BPP_TRANSPORT__CONNECT: '["tcp/bpp-router:7447"]'
  BPP_TRANSPORT__MULTICAST_SCOUTING: "false"
  BPP_TRANSPORT__SHARED_MEMORY: "false"
---
# configs/wahba_sac_bpp.yaml (tests/test_deploy.py keeps the two equal). For another run:
#   kubectl create configmap bpp-config --from-file=run.yaml=configs/<name>.yaml \
#       --dry-run=client -o yaml | kubectl apply -f -
apiVersion: v1
kind: ConfigMap
metadata:
  name: bpp-config
data:
  run.yaml: |
    run_id: wahba-sac-bpp
    seed: 0
    env:
      name: bpp/Wahba-v0
      num_envs: 8
      wahba:
        n_matches: 32
        noise_sigma: 0.01
        max_angle_deg: 180.0
    algo: sac
    head:
      kind: bpp_rotation
    sac:
      learning_rate: 1.0e-3
      buffer_size: 20000
      batch_size: 64
      learning_starts: 256
      replay_ratio: 1.0
      n_critics: 1
      ent_coef: auto_0.01
      net:
        encoder: pointnet
        pointnet:
          conv_widths: [16, 32, 64]
          head_widths: [64]
          features_dim: 64
        hidden: [64, 64]
    actor:
      steps_per_batch: 4
      max_unconsumed: 2
    total_steps: 15000
    eval_every: 2500
    checkpoint_every: 2500
    eval_episodes: 500
    log_every: 1000
    threads: 1
