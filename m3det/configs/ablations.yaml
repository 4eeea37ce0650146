# The paper's ablation tables (Tables VI-IX) and the honest controls, as data for `m3det ablate --table NAME`.
# Each table: its title, the mark columns printed before the figures, the `--set` overrides every stage-2 variant of
# the table shares (`base`), how many seeds each trained variant runs by default, and its variants (rows, in the
# paper's order). A variant's kind:
#   stage1           the stage-1 checkpoint itself (no training; `base` and `set` do not apply)
#   stage1_tracked   stage 1's detections (the stage1 row's files) through the tracker with `set` and the coasting
#                    tracks tracking.continuation outputs added: the tracker alone, no training (`base` does not apply)
#   stage2           stage 2 trained from the stage-2 cache with `base` + `set`
#   stage1_finetune  stage 1 trained on from its checkpoint for training.stage2_epochs epochs (control (a))
# `marks`: one entry per mark column; true prints a check, a string prints itself.
# layout: marks (per-class or mAP figures after the marks), length (mAP with the improvement over the first row),
# controls (mean +- std over seeds, and whether `reference` beats every other row by more than 2 std).
tables:
  components:
    title: "Table VI: key components (baseline = stage 1)"
    layout: marks
    per_class: true
    columns: [Baseline, MSTR, GOA, LGA]
    base: []
    seeds: 1
    variants:
      - {name: baseline, kind: stage1, marks: [true, false, false, false]}
      - {name: mstr_goa, kind: stage2, marks: [true, true, true, false], set: [model.stage2.use_lga=false]}
      - {name: mstr_lga, kind: stage2, marks: [true, true, false, true], set: [model.stage2.use_goa=false]}
      - {name: mstr_goa_lga, kind: stage2, marks: [true, true, true, true], set: []}
  goa:
    title: "Table VII: global-level aggregation (GOA), LGA off"
    layout: marks
    per_class: false
    columns: [Hypothesis, PE, RG]
    base: [model.stage2.use_lga=false]
    seeds: 1
    variants:
      - name: single
        kind: stage2
        marks: [Single, false, false]
        set: [model.stage2.multi_hypothesis=false, model.stage2.position_embedding=false,
              model.stage2.radar_guidance=false]
      - name: multi
        kind: stage2
        marks: [Multi, false, false]
        set: [model.stage2.position_embedding=false, model.stage2.radar_guidance=false]
      - name: multi_pe
        kind: stage2
        marks: [Multi, true, false]
        set: [model.stage2.radar_guidance=false]
      - name: multi_rg
        kind: stage2
        marks: [Multi, false, true]
        set: [model.stage2.position_embedding=false]
      - {name: multi_pe_rg, kind: stage2, marks: [Multi, true, true], set: []}
  lga:
    title: "Table VIII: local-level aggregation (LGA), GOA off"
    layout: marks
    per_class: false
    columns: [CRE, CDA]
    base: [model.stage2.use_goa=false]
    seeds: 1
    variants:
      # without crop region expansion the window is the object's own F_G cell (K = 1)
      - name: plain
        kind: stage2
        marks: [false, false]
        set: [model.stage2.crop_expansion=1, model.stage2.deformable_attention=false]
      - {name: cre, kind: stage2, marks: [true, false], set: [model.stage2.deformable_attention=false]}
      - {name: cre_cda, kind: stage2, marks: [true, true], set: []}
  length:
    title: "Table IX: input sequence length (1 frame = stage 1)"
    layout: length
    columns: [Length]
    base: []
    seeds: 1
    variants:
      - {name: frames1, kind: stage1, marks: [1 frame]}
      - {name: frames2, kind: stage2, marks: [2 frames], set: [model.stage2.num_frames=2]}
      - {name: frames3, kind: stage2, marks: [3 frames], set: [model.stage2.num_frames=3]}
      - {name: frames4, kind: stage2, marks: [4 frames], set: [model.stage2.num_frames=4]}
      - {name: frames5, kind: stage2, marks: [5 frames], set: [model.stage2.num_frames=5]}
  controls:
    title: "Stage 2 against its controls"
    layout: controls
    reference: stage2
    columns: [Model]
    base: []
    seeds: 3
    variants:
      - {name: stage1, kind: stage1, marks: [stage 1]}
      # The tracker alone: stage 1's boxes and its coasting tracks' predictions (continuation whatever the preset
      # says; rescored where the preset rescores, as the stage-2 rows are).
      - name: stage1_tracked
        kind: stage1_tracked
        marks: ["stage 1 + track continuation"]
        set: [tracking.continuation.enabled=true]
      # Fine-tuned at lr 0.0002, a tenth of the presets' lr: restarting the one-cycle schedule at the full lr knocked the
      # synthetic stage 1 from 46.0 to 20.5 mAP at epoch 2 of 3 (docs/BENCHMARKS.md), a control that stage 2
      # beats for the wrong reason.
      - {name: finetune, kind: stage1_finetune, marks: ["(a) stage 1 + stage-2 epochs"], set: [training.lr=0.0002]}
      - {name: no_history, kind: stage2, marks: ["(b) stage 2, n = 1"], set: [model.stage2.num_frames=1]}
      - name: shuffled
        kind: stage2
        marks: ["(c) stage 2, history shuffled across tracks"]
        set: [model.stage2.control_shuffle_history=true]
      - {name: stage2, kind: stage2, marks: [stage 2], set: []}
