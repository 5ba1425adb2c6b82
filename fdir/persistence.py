"""Saving trained detectors and isolators with their feature definition, and loading them with checks.

A saved model is a joblib file holding a dict: ``format`` ("fdir-model"), ``version``, ``kind``
("detector"/"isolator"), ``name`` (registry name), ``component`` (the fitted object), ``extractor`` (the
fitted :class:`fdir.features.FeatureExtractor` it was trained on), ``feature_definition`` and
``feature_hash`` (:meth:`FeatureExtractor.definition` / ``definition_hash``), ``columns`` (what it reads),
``data_hash`` (of the training database), ``versions`` (numpy, scikit-learn, Python) and ``metrics``.

:func:`load_model` refuses, with a message naming what differs, a file whose extractor does not hash to its
recorded feature hash, a model trained on other features than the ones asked for (``features=``: an
extractor, its hash or its definition), or on another database (``data_hash=``). The loaded component
carries ``feature_hash_``, ``extractor_`` and ``data_hash_``, so a :class:`fdir.pipeline.Pipeline` given other
features refuses it too.
"""

from __future__ import annotations

import platform
from pathlib import Path
from typing import Any

from fdir.features import FeatureExtractor, FeatureMismatchError

__all__ = ["DataMismatchError", "describe_difference", "load_model", "save_model"]

FORMAT = "fdir-model"
#: 2: detectors and isolators are the meta classes (``ClassifierDetector(estimator=...)``, …).
FORMAT_VERSION = 2


class DataMismatchError(ValueError):
    """A model was trained on another database than the one named."""


def _summary(definition: dict[str, Any]) -> str:
    return " + ".join(f"{b['block']}({len(b['columns'])})" for b in definition.get("blocks", []))


def describe_difference(a: dict[str, Any], b: dict[str, Any]) -> str:
    """Human-readable difference between two feature definitions (``a`` the model's, ``b`` the offered)."""
    ba = {x["block"]: x for x in a.get("blocks", [])}
    bb = {x["block"]: x for x in b.get("blocks", [])}
    out = []
    for name in ba.keys() - bb.keys():
        out.append(f"block {name!r} missing from the offered features")
    for name in bb.keys() - ba.keys():
        out.append(f"block {name!r} not in the model's features")
    for name in ba.keys() & bb.keys():
        x, y = ba[name], bb[name]
        if x["params"] != y["params"]:
            diff = {k: (x["params"].get(k), y["params"].get(k)) for k in set(x["params"]) | set(y["params"])
                    if x["params"].get(k) != y["params"].get(k)}
            out.append(f"block {name!r} parameters differ (model, offered): {diff}")
        if x["columns"] != y["columns"]:
            out.append(f"block {name!r} columns differ ({len(x['columns'])} vs {len(y['columns'])})")
        if x.get("fitted") != y.get("fitted"):
            out.append(f"block {name!r} was fitted on other data (digest {x.get('fitted')} vs {y.get('fitted')})")
    if [x["block"] for x in a.get("blocks", [])] != [x["block"] for x in b.get("blocks", [])] and not out:
        out.append("blocks in another order")
    return "; ".join(out) or "definitions differ"


def save_model(component: Any, path: str | Path, extractor: FeatureExtractor, name: str, data_hash: str = "",
               metrics: dict[str, Any] | None = None) -> Path:
    """Write a fitted detector/isolator with its feature definition (see the module docstring)."""
    import joblib
    import numpy
    import sklearn

    if not hasattr(component, "columns_idx_"):
        raise ValueError(f"save_model: {type(component).__name__} is not fitted")
    if component.is_oracle:
        raise ValueError("save_model: reference components (oracles) read ground truth and are not saved")
    names = [str(c) for c in component.feature_names_in_]
    if names != list(extractor.names_):
        raise FeatureMismatchError("save_model: the component was not fitted on this extractor's columns")
    bundle = {
        "format": FORMAT, "version": FORMAT_VERSION, "kind": component.kind, "name": name,
        "component": component, "extractor": extractor, "feature_definition": extractor.definition(),
        "feature_hash": extractor.definition_hash, "columns": [str(c) for c in component.columns_in_],
        "data_hash": data_hash, "metrics": dict(metrics or {}),
        "versions": {"numpy": numpy.__version__, "sklearn": sklearn.__version__,
                     "python": platform.python_version()},
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    joblib.dump(bundle, tmp)
    tmp.replace(path)
    return path


def load_model(path: str | Path, features: Any = None, data_hash: str | None = None,
               return_bundle: bool = False) -> Any:
    """Load a model saved by :func:`save_model`, checking its features (and optionally its database).

    Parameters
    ----------
    path : path
    features : FeatureExtractor, str (feature hash) or dict (definition), optional
        The features the caller will feed; a model trained on others raises :class:`FeatureMismatchError`.
    data_hash : str, optional
        The training database the caller expects; another raises :class:`DataMismatchError`.
    return_bundle : bool
        Return the whole saved dict instead of the component.
    """
    import joblib

    try:
        bundle = joblib.load(path)
    except (AttributeError, ModuleNotFoundError) as exc:
        raise ValueError(f"{path}: saved by another version of fdir (its classes no longer exist: {exc}); "
                         "retrain it (python -m fdir.train)") from exc
    if not (isinstance(bundle, dict) and bundle.get("format") == FORMAT):
        raise ValueError(f"{path}: not an fdir model file")
    if bundle.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: model format version {bundle.get('version')}, this code reads {FORMAT_VERSION}")
    ex: FeatureExtractor = bundle["extractor"]
    if ex.definition_hash != bundle["feature_hash"]:
        raise FeatureMismatchError(f"{path}: its extractor hashes to {ex.definition_hash}, the file records "
                                   f"{bundle['feature_hash']} (saved by other code or altered)")
    if features is not None:
        if isinstance(features, FeatureExtractor):
            want_hash, want_def = features.definition_hash, features.definition()
        elif isinstance(features, dict):
            import hashlib
            import json

            want_def = features
            want_hash = hashlib.sha256(json.dumps(features, sort_keys=True, separators=(",", ":"),
                                                  default=str).encode()).hexdigest()[:16]
        else:
            want_hash, want_def = str(features), None
        if want_hash != bundle["feature_hash"]:
            detail = describe_difference(bundle["feature_definition"], want_def) if want_def else "hash differs"
            raise FeatureMismatchError(
                f"{path}: model {bundle['name']!r} was trained on features {bundle['feature_hash']} "
                f"[{_summary(bundle['feature_definition'])}], offered {want_hash}: {detail}")
    if data_hash is not None and data_hash != bundle["data_hash"]:
        raise DataMismatchError(f"{path}: model {bundle['name']!r} was trained on database {bundle['data_hash']}, "
                                f"expected {data_hash}")
    comp = bundle["component"]
    comp.feature_hash_ = bundle["feature_hash"]
    comp.data_hash_ = bundle["data_hash"]
    comp.extractor_ = ex
    comp.feature_summary_ = _summary(bundle["feature_definition"])
    return bundle if return_bundle else comp
