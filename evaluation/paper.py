"""The paper's reference numbers: Zhang, Wang, Vallery, *Learning-based NLOS Detection and
Uncertainty Prediction of GNSS Observations with Transformer-Enhanced LSTM Network*, ITSC 2023.

:data:`PAPER` holds the numbers transcribed from its tables (keys ``table1`` ... ``table7``,
``error_mae_m``), :data:`PAPER_NAMES` the model names as the paper writes them. ``fgo-report``
prints them next to this toolkit's (:mod:`evaluation.report_md`).
"""

from __future__ import annotations

from typing import Any

__all__ = ["PAPER", "PAPER_NAMES"]


def _pm(lp: float, lr: float, lf: float, np_: float, nr: float, nf: float, acc: float) -> dict[str, float]:
    """One model's row of a paper table: LOS and NLOS precision / recall / F1, accuracy."""
    return {"los_precision": lp, "los_recall": lr, "los_f1": lf, "nlos_precision": np_, "nlos_recall": nr,
            "nlos_f1": nf, "accuracy": acc}


#: Numbers transcribed from the paper (Zhang, Wang, Vallery, ITSC 2023), by table.
PAPER: dict[str, Any] = {
    "table1": {  # duration s, n_avg, n_max, sigma_max m, R_LOS %, R_NLOS %
        "HK": (10573, 17, 25, 1058.13, 60.62, 39.38), "AC": (2366, 6, 8, 640.32, 81.13, 18.87),
        "DUS": (810, 7, 11, 355.74, None, None)},
    "table2": {"svm": _pm(.87, .86, .86, .72, .74, .73, .82), "xgboost": _pm(.90, .88, .89, .77, .80, .78, .85),
               "lstm": _pm(.80, .96, .87, .85, .51, .64, .81), "attn_lstm": _pm(.90, .91, .90, .80, .79, .80, .87)},
    "table3": {"svm": _pm(.80, 1.00, .89, .39, .01, .01, .80), "svm_balanced": _pm(.91, .72, .80, .38, .70, .49, .72),
               "xgboost": _pm(.86, .88, .87, .47, .42, .45, .79), "lstm": _pm(.86, .83, .84, .40, .47, .43, .76),
               "attn_lstm": _pm(.86, .90, .88, .51, .42, .46, .81)},
    "table4": {"HK": (49.0, 7.0, 34.0), "AC": (57.0, 22.0, 49.0)},
    "table5": {"svm": _pm(.88, .82, .85, .42, .54, .47, .77), "xgboost": _pm(.87, .74, .80, .32, .54, .40, .70),
               "lstm": _pm(.86, .81, .84, .35, .45, .39, .74), "attn_lstm": _pm(.89, .79, .84, .40, .60, .48, .75)},
    "table6": {"no_attention": _pm(.83, .91, .87, .76, .63, .69, .82),
               "no_bilstm": _pm(.81, .91, .86, .76, .57, .65, .80)},
    "table7": {"svm": (64.83, 35.17), "xgboost": (58.68, 41.32), "lstm": (76.74, 23.26), "attn_lstm": (74.76, 25.24)},
    "error_mae_m": {"lstm": 6.53, "attn_lstm": 5.68},
}

#: Model names as the paper writes them.
PAPER_NAMES = {"svm": "SVM", "svm_balanced": "SVM*", "xgboost": "XGBoost", "lstm": "DL [Zhang 2021] (lstm)",
               "attn_lstm": "DL (ours) (attn_lstm)", "no_attention": "w/o Att. Mecha.", "no_bilstm": "w/o BiLSTM"}
