"""The paper's own numbers, quoted from its tables, for the reproduce report to set beside a run's.

Every figure is in percent (Tables 2-4) or seconds (Table A2), exactly as printed; each table
names where it comes from. The paper's environments are four ALFRED / AI2-THOR household floor
plans (Kitchen, Bathroom, Living Room, Bedroom) and its VLM backbones are hosted models; this
project runs four BabyAI workspaces instead (docs/evaluation.md, "Deviations from the paper").
"""

from __future__ import annotations

# Table 2 (Section 5.4, "Assessment-Driven Policy Optimization"): maximum task-completion rate (%),
# mean ± std; "Average" is the mean of the four workspaces' means (and of their stds).
TABLE2_SOURCE = "Table 2 (Section 5.4): maximum task-completion rates, mean ± std"
TABLE2_WORKSPACES = ("Kitchen", "Bathroom", "Living Room", "Bedroom")
TABLE2: dict[str, dict[str, tuple[float, float]]] = {
    "oracle": {
        "Kitchen": (79.0, 2.0),
        "Bathroom": (87.0, 6.0),
        "Living Room": (70.0, 2.0),
        "Bedroom": (65.0, 3.0),
        "Average": (75.3, 3.3),
    },
    "clip": {
        "Kitchen": (6.0, 7.0),
        "Bathroom": (0.0, 0.0),
        "Living Room": (0.0, 0.0),
        "Bedroom": (6.0, 2.0),
        "Average": (3.0, 2.3),
    },
    "r3m": {
        "Kitchen": (11.0, 3.0),
        "Bathroom": (34.0, 9.0),
        "Living Room": (32.0, 8.0),
        "Bedroom": (18.0, 2.0),
        "Average": (23.8, 5.5),
    },
    "roboclip": {
        "Kitchen": (26.0, 5.0),
        "Bathroom": (36.0, 10.0),
        "Living Room": (30.0, 5.0),
        "Bedroom": (25.0, 4.0),
        "Average": (29.3, 6.0),
    },
    "alva": {
        "Kitchen": (68.0, 1.0),
        "Bathroom": (70.0, 6.0),
        "Living Room": (50.0, 0.0),
        "Bedroom": (43.0, 4.0),
        "Average": (57.8, 2.8),
    },
}

# Table 3 (Section 5.5, ablations): evaluative scoring, mean ± std over the four environments.
TABLE3_SOURCE = "Table 3 (Section 5.5): data-fusion ablations, evaluative scoring, mean ± std over environments"
TABLE3: dict[str, dict[str, tuple[float, float]]] = {  # keyed by evaluation.runner.ABLATIONS
    "video": {"accuracy": (45.3, 3.3), "precision": (92.3, 2.3), "recall": (35.5, 2.8), "f1": (50.8, 3.9)},
    "timesteps": {"accuracy": (48.3, 3.5), "precision": (97.3, 1.3), "recall": (38.3, 3.8), "f1": (54.5, 4.4)},
    "actions": {"accuracy": (64.8, 4.0), "precision": (99.3, 0.5), "recall": (56.0, 3.8), "f1": (70.9, 3.4)},
    "both": {"accuracy": (71.5, 3.5), "precision": (99.5, 0.8), "recall": (63.8, 3.8), "f1": (77.2, 3.4)},
}

# Table 4 (Section 5.5): preference-based against evaluative feedback, the fully integrated input.
TABLE4_SOURCE = "Table 4 (Section 5.5): preference-based vs evaluative feedback, mean ± std"
TABLE4: dict[str, dict[str, tuple[float, float]]] = {
    "preference": {"accuracy": (38.3, 5.5), "precision": (88.8, 4.3), "recall": (27.5, 6.3), "f1": (41.8, 4.7)},
    "evaluative": {"accuracy": (71.5, 3.5), "precision": (99.5, 0.8), "recall": (63.8, 3.8), "f1": (77.2, 3.4)},
}

# Table A2 (Appendix A.2): per-stage querying latency (s) and Stage 1's share (%).
TABLE_A2_SOURCE = "Table A2 (Appendix A.2): per-stage querying latency per backbone"
TABLE_A2: dict[str, dict[str, float]] = {
    "Gemini 1.5 Flash": {"stage1_s": 15.7, "stage2_s": 1.3, "total_s": 17.0, "stage1_share": 92.4},
    "GPT-4o mini": {"stage1_s": 38.8, "stage2_s": 0.8, "total_s": 39.6, "stage1_share": 98.0},
    "Gemini 1.5 Pro": {"stage1_s": 25.0, "stage2_s": 1.6, "total_s": 26.6, "stage1_share": 94.0},
    "Qwen2-VL-72B": {"stage1_s": 912.2, "stage2_s": 3.6, "total_s": 915.8, "stage1_share": 99.6},
    "GPT-4o": {"stage1_s": 29.5, "stage2_s": 0.8, "total_s": 30.3, "stage1_share": 97.4},
}

# Section 4.3 and Appendix A: the protocol's sizes.
DATA_PER_ENVIRONMENT = 500  # "approximately 500 trajectories per environment"
SEGMENT_LENGTH = 10  # "Unless otherwise specified, the segment length is 10 frames"
