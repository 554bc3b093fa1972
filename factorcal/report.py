"""Human-readable summaries of a solution (the console lines of ``factorcal calibrate``)."""

from __future__ import annotations

from .result import result_document


def summary_lines(solution) -> list[str]:
    doc = result_document(solution)
    unit = doc["length_unit"]
    lines = [
        f"solved {solution.problem.n_residuals} residuals, {solution.problem.n_params} unknowns "
        f"in {solution.iterations} LM iterations, {solution.seconds:.2f} s; "
        f"chi2/dof = {solution.chi2 / max(solution.dof, 1):.3f}"
    ]
    for name, e in doc["transforms"].items():
        t = ", ".join(f"{x:.3f}" for x in e["translation"])
        st = ", ".join(f"{x:.3f}" for x in e["std_translation"])
        sr = ", ".join(f"{x:.3f}" for x in e["std_rotation_deg"])
        lines.append(f"{name}: t = [{t}] {unit} (1 sigma [{st}] {unit}; rotation [{sr}] deg)")
    for name, e in doc.get("pixel_spacing", {}).items():
        v = ", ".join(f"{x:.6f}" for x in e["value"])
        s = ", ".join(f"{x:.6f}" for x in e["std"])
        lines.append(f"pixel_spacing/{name}: [{v}] {unit}/px (1 sigma [{s}])")
    for name, e in doc.get("intrinsics", {}).items():
        lines.append(
            f"intrinsics/{name}: fx {e['fx']:.2f} +- {e['std']['fx']:.2f}, "
            f"fy {e['fy']:.2f} +- {e['std']['fy']:.2f}, cx {e['cx']:.2f} +- {e['std']['cx']:.2f}, "
            f"cy {e['cy']:.2f} +- {e['std']['cy']:.2f} px"
        )
    for name, e in doc.get("points", {}).items():
        v = ", ".join(f"{x:.3f}" for x in e["value"])
        s = ", ".join(f"{x:.3f}" for x in e["std"])
        lines.append(f"points/{name}: [{v}] {unit} (1 sigma [{s}])")
    for name, e in doc.get("time_offsets", {}).items():
        lines.append(f"time_offsets/{name}: {e['value'] * 1e3:.2f} ms (1 sigma {e['std'] * 1e3:.2f} "
                     "ms; stream time = observation time + offset)")
    for label, e in doc["residuals"].items():
        extra = f" {e['rms']:.3f} {e.get('unit', '')}" if "rms" in e else ""
        lines.append(f"residuals {label} ({e['source']}, {e['count']} rows):{extra}, "
                     f"whitened rms {e['rms_whitened']:.3f}")
    return lines
