# Aachen Day-Night v1.0: the former name of sift_lecot.yaml (LeCoT on the wide candidates), kept so that older
# commands still run; since 2026-12-19 without the 15-match floor (add `--set matcher.min_matches=15` for it).
extends: sift_lecot.yaml
