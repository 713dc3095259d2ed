"""``estimate.html``: the estimate, its interval, the stages or levels and the failing runs.

Self-contained (no scripts, no external files), rendered from ``estimate.json`` alone with
autoescaping, so text from a campaign file cannot inject markup.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jinja2

from ncsverify.results import write_text_atomic

PAGE_FILE = "estimate.html"

_TEMPLATE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<title>estimate {{ s.invariant }} — {{ s.method }}</title>
<style>
body { font-family: system-ui, sans-serif; margin: 2em; max-width: 70em; }
table { border-collapse: collapse; margin: 1em 0; }
td, th { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }
th { background: #eee; } td.l, th.l { text-align: left; }
.refused { color: #a00; font-weight: bold; } .ok { color: #060; font-weight: bold; }
code { background: #f4f4f4; padding: 0 0.2em; }
</style></head><body>
<h1>P({{ s.invariant }} violated) by {{ s.method }}</h1>
{% if s.reported %}
<p class="ok" id="estimate">p̂ = {{ "%.4g"|format(s.probability) }},
{{ "%.0f"|format(100 * s.confidence) }} % interval [{{ fmt(s.interval[0]) }},
{{ fmt(s.interval[1]) }}], coefficient of variation {{ fmt(s.cov) }}
{% if s.cov > s.target_cov %}(above the target {{ s.target_cov }}: inconclusive){% endif %}</p>
{% else %}
<p class="refused" id="estimate">No estimate: {{ s.refused }}</p>
{% endif %}
<p>The interval is asymptotic ({{ "normal, p̂ ± z·se" if s.method == "cross-entropy" else
"log-normal, p̂·exp(±z·√log(1+δ²))" }}), not an exact bound; the probability is that of a run
of the campaign violating the invariant (margin below −tolerance), assumptions not conditioned
on.</p>
<table>
<tr><th class="l">simulations</th><td>{{ s.evaluations }}</td></tr>
<tr><th class="l">failing samples (final stage / last level, chain states counted)</th>
<td>{{ s.failures }}</td></tr>
<tr><th class="l">effective sample size</th><td>{{ fmt(s.ess) }}</td></tr>
{% if s.method == "cross-entropy" %}
<tr><th class="l">largest weight share</th><td>{{ fmt(s.max_weight_share) }}</td></tr>
<tr><th class="l">Pareto k̂ of the weights</th><td>{{ fmt(s.pareto_k) }}</td></tr>
<tr><th class="l">tilt groups</th><td>{{ s.inputs.tilt_groups }}</td></tr>
{% endif %}
<tr><th class="l">errored runs</th><td>{{ s.errored_runs }}</td></tr>
<tr><th class="l">inputs (uniforms)</th><td>{{ s.inputs.dimension }}</td></tr>
</table>
{% for e in s.errors %}<p class="refused">error: {{ e }}</p>{% endfor %}
<h2>{{ "Stages" if s.method == "cross-entropy" else "Levels" }}</h2>
<table id="stages"><tr><th class="l">stage</th><th>simulations</th><th>failing</th>
<th>{{ "elite margin γ" if s.method == "cross-entropy" else "level b" }}</th>
<th>acceptance</th><th class="l">largest tilts</th></tr>
{% for st in s.stages %}<tr><td class="l">{{ st.kind }} {{ st.index }}</td>
<td>{{ st.evaluations }}</td><td>{{ st.failures }}</td><td>{{ fmt(st.threshold) }}</td>
<td>{{ fmt(st.acceptance) }}</td>
<td class="l">{% for k, v in st.get('largest_tilts', {}).items() %}{{ k }}: {{ "%.3g"|format(v) }}
{%- if not loop.last %}; {% endif %}{% endfor %}</td></tr>
{% endfor %}</table>
<h2>Failing runs, the most likely first</h2>
{% if s.failing_runs %}
<p>Ranked by ‖Φ⁻¹(u)‖, the distance to the nominal point in standard-normal space (the
most likely failing run is the nearest). Replay one with
<code>python -m ncsverify replay {{ folder }} --run N</code>.</p>
<table id="failures"><tr><th>run</th><th class="l">stage</th><th>limit state</th>
<th>log weight</th><th>‖z‖</th></tr>
{% for f in s.failing_runs %}<tr><td>{{ f.run_index }}</td><td class="l">{{ f.stage }}</td>
<td>{{ "%.4g"|format(f.limit_state) }}</td><td>{{ "%.4g"|format(f.log_weight) }}</td>
<td>{{ "%.4g"|format(f.z_norm) }}</td></tr>
{% endfor %}</table>
{% else %}<p>No run failed.</p>{% endif %}
</body></html>
"""


def _fmt(x: Any) -> str:
    return "—" if x is None else f"{x:.4g}"


def write_page(out_dir: str | Path, summary: dict[str, Any]) -> Path:
    """Write ``OUT/estimate.html`` from the summary ``estimate.json`` holds."""
    env = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined)
    html = env.from_string(_TEMPLATE).render(s=summary, fmt=_fmt, folder=str(out_dir))
    return write_text_atomic(Path(out_dir) / PAGE_FILE, html)
