# optimize: multiview RGB-D optimisation of identity, albedo, per-view lighting and poses
# (hifihead optimize), from the selected views and fit-init. config.yaml: optimize (model =
# the shape basis: by default build_3dmm.combined (rule combine_basis), or the ICT package; every other key
# is a setting of hifihead/fitting/settings.py, passed as --set KEY=VALUE).

OPT = config.get("optimize", {}) or {}


rule optimize:
    input:
        views=rules.select_frames.output.views,
        init=rules.fit_init.output.fit,
        model=fit_model,
        albedo=ALBEDO_DIR,
    output:
        fit=directory(f"{RESULTS}/{{capture}}/optimize"),
    log:
        f"logs/{{capture}}/optimize.log",
    params:
        sets=" ".join(optimize_sets(OPT)),
        hifihead=HIFIHEAD,
    # two processes: the geometry (Gauss-Newton, vertex refinement) beside torch's import and
    # the appearance (fitting/geometry_worker.py; --set geometry_first.worker=false: one)
    threads: 2
    resources:
        mem_mb=3000,
        runtime=20,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} optimize {input.views:q} {input.init:q} --out {output.fit:q} --model {input.model:q} "
        "--albedo {input.albedo:q} {params.sets} --quiet > {log:q} 2>&1"
