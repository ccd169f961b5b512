"""Optional fused per-period kernel of the control loop: one compiled call per drain (a CPython extension).

`device.rx_kernel` made the receive work (decode, E2E, alive counter, sample assembly, SI) one C call,
but on this class of machine every distinct piece of Python a period touches after the sleep costs
several times its warm cost, so the Python glue around that call (building the id and payload arrays,
reading the result slots, the observation, delay compensation, plausibility and range / NaN checks,
the log events) still dominated the paced period. This module is the same receive kernel (the very
C source of `device.rx_kernel`, compiled into a CPython extension module, on the same state) plus, in
the same call:

* the frames taken straight from the drained message objects (``arbitration_id``, ``data``,
  ``is_error_frame``, ``is_extended_id``), no Python lists;
* per completed sample `device.observation.ObservationBuilder.update` (sample clock from sample-id
  steps with the fixed or estimated MCU period, the 2nd-order low-pass differentiator, the right
  heel-strike stride tracker, the left GRF rule ``mirror`` / ``zero`` / ``fsr``, the calibration's
  affine map), the delay compensation of modes ``none`` and ``scale_shift``
  (`device.delay.ScaleShift`), `device.plausibility.StuckEncoderDetector`;
* after the drain the loop's NaN / inf and range checks of the newest sample (`Controller._check`):
  all clear, the inputs are cleared in C; anything else (a value out of range or not finite) goes
  to the Python `_check`, so every fault message is worded by the reference code;
* the log events of the drain (``/can/rx`` per frame, ``/sensors`` per sample, ``/observation``), the
  same tuples the Python path appends, and the controller attributes it sets (``obs``,
  ``obs_policy``, ``sample_id``, ``samples``, the observation's ``si`` / ``values`` / ``t_s``,
  `CycleInputs.last_sample_ns`, ``_stuck_reason``).

Frames the fast path does not take (MCU_STATUS and other non-sensor contract frames, CRC or counter
errors, error frames, foreign or 29-bit ids, short payloads) make the call return ``-1`` with the
per-frame result codes of `device.rx_kernel` in its buffer: the loop then walks them in Python as on
the `device.rx_kernel` path and lets the kernel consume each completed sample (`consume`), so the
decisions and the log stay those of the reference code. Predictive delay modes keep the
`device.rx_kernel` path (their estimators are numpy code).

Built at first use with the system C compiler and the running interpreter's headers into the same
cache as `device.rx_kernel` (`device.cbuild`); ``AFO_DEVICE_KERNEL=python``, no compiler, no headers
or a failed build keep the other paths (`unavailable_reason()`). The pure-Python path stays the
reference: `tests/test_device_rx_kernel.py` runs the loop on it and on this kernel over the same random,
corrupted and fault streams and compares every output, log event and safety decision bit for bit.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import os
import subprocess
import sys
import sysconfig
from pathlib import Path
from typing import Any, Optional

from device.cbuild import build_error, build_library
from device.rx_kernel import _CFLAGS as RX_CFLAGS
from device.rx_kernel import _SOURCE as RX_SOURCE
from device.rx_kernel import SI_NAMES, _cache_dir

__all__ = ["StepKernel", "available", "record_sender", "unavailable_reason"]

MODULE = "afo_step"

_EXT = r"""
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stddef.h>
#include <errno.h>
#include <sys/socket.h>
""" + RX_SOURCE + r"""

#define NSI 12            /* SI_NAMES (11) + orthosis_velocity */
#define MIRROR_CAP 8193   /* device.observation._Mirror maxlen 8192 (+1: append before popleft) */

typedef struct {
    PyObject_HEAD
    rx_state *s;
    PyObject *owner;                  /* the RxKernel whose ctypes state this is */
    PyObject *observation;            /* the loop's ObservationBuilder (si / values / t_s are set on it) */
    PyObject *stuck_fmt;              /* callable(angle, held_ns, change_bw) -> reason */
    int max_frames;
    uint16_t *ids; uint8_t *data; int32_t *codes; double *samples;
    /* ObservationBuilder._advance_time */
    int has_mcu_dt; double mcu_dt, nominal_dt;
    int has_est; double period_est; int64_t est_t; int64_t est_n;
    int has_last; int64_t last_t_ns; int32_t last_id;
    double t_s;
    /* LowPassDifferentiator */
    double wc, wc2, zw2, vy, vv; int vinit;
    /* StrideTracker */
    double thr, def_stride, min_stride; int armed; int has_strike; double last_strike;
    double strides[3]; int nstr; int has_median; double median;
    /* _Mirror */
    double *mt, *mv; int mhead, mlen;
    int left_mode;                    /* 0 zero, 1 mirror, 2 fsr */
    double bw;
    int identity; double aff_s[8], aff_o[8];
    int delay_mode;                   /* 0 none, 1 scale_shift */
    double ss_as, ss_ab, ss_gs, ss_gb;
    /* StuckEncoderDetector */
    double st_bw, st_change; int64_t st_window;
    int st_has; double st_angle; int64_t st_since; double st_lo, st_hi;
    /* range checks: observation index / SI index, limits, in config order */
    int n_obs_lim; int obs_lim_i[8]; double obs_lim_lo[8], obs_lim_hi[8];
    int n_si_lim; int si_lim_i[NSI]; double si_lim_lo[NSI], si_lim_hi[NSI];
    /* interned names */
    PyObject *si_key[NSI];
    PyObject *t_rx, *t_sensors, *t_obs;
    PyObject *a_obs, *a_pol, *a_sid, *a_samples, *a_si, *a_values, *a_t_s, *a_last_sample, *a_stuck;
    PyObject *a_non_finite, *a_out_of_range;
    PyObject *a_arb, *a_data, *a_err, *a_ext;
    /* non-sensor contract frames taken on the fast path (Controller._other_frame) */
    int id_status, q_state, q_reset, id_pcctl, q_estop;
    PyObject *a_ignore, *a_last_status, *a_mcu_state, *a_mcu_reset, *a_estop_req;
    /* last sample consumed */
    PyObject *last_si, *last_obs, *last_pol;
    double last_si_v[NSI]; int last_si_present[NSI];
} StepObject;

static void Step_dealloc(StepObject *k)
{
    PyMem_Free(k->ids); PyMem_Free(k->data); PyMem_Free(k->codes); PyMem_Free(k->samples);
    PyMem_Free(k->mt); PyMem_Free(k->mv);
    Py_XDECREF(k->owner); Py_XDECREF(k->observation); Py_XDECREF(k->stuck_fmt);
    for (int i = 0; i < NSI; ++i) Py_XDECREF(k->si_key[i]);
    Py_XDECREF(k->t_rx); Py_XDECREF(k->t_sensors); Py_XDECREF(k->t_obs);
    Py_XDECREF(k->a_obs); Py_XDECREF(k->a_pol); Py_XDECREF(k->a_sid); Py_XDECREF(k->a_samples);
    Py_XDECREF(k->a_si); Py_XDECREF(k->a_values); Py_XDECREF(k->a_t_s); Py_XDECREF(k->a_last_sample);
    Py_XDECREF(k->a_stuck); Py_XDECREF(k->a_non_finite); Py_XDECREF(k->a_out_of_range);
    Py_XDECREF(k->a_arb); Py_XDECREF(k->a_data); Py_XDECREF(k->a_err); Py_XDECREF(k->a_ext);
    Py_XDECREF(k->last_si); Py_XDECREF(k->last_obs); Py_XDECREF(k->last_pol);
    Py_XDECREF(k->a_ignore); Py_XDECREF(k->a_last_status); Py_XDECREF(k->a_mcu_state); Py_XDECREF(k->a_mcu_reset);
    Py_XDECREF(k->a_estop_req);
    Py_TYPE(k)->tp_free((PyObject *)k);
}

/* ------------------------------------------------------------------ observation (per sample) */

static double advance_time(StepObject *k, int32_t sid, int64_t t_ns)
{
    if (!k->has_last) {
        k->has_last = 1; k->last_t_ns = t_ns; k->last_id = sid; k->est_t = t_ns; k->est_n = 0;
        return 0.0;
    }
    const int64_t steps = (int64_t)((sid - k->last_id) & 4095);
    k->last_t_ns = t_ns; k->last_id = sid;
    double period;
    if (k->has_mcu_dt) {
        period = k->mcu_dt;
    } else {
        const int64_t n = k->est_n + steps;
        const int64_t span = t_ns - k->est_t;
        if (span >= 20000000 && n > 0) {
            const double measured = (double)span * 1e-9 / (double)n;
            k->period_est = k->has_est ? 0.9 * k->period_est + 0.1 * measured : measured;
            k->has_est = 1;
            k->est_t = t_ns; k->est_n = 0;
        } else {
            k->est_n = n;
        }
        period = k->has_est ? k->period_est : k->nominal_dt;
    }
    const double dt = (double)steps * period;
    k->t_s += dt;
    return dt;
}

static double vel_update(StepObject *k, double u, double dt)
{
    if (!k->vinit) { k->vy = u; k->vv = 0.0; k->vinit = 1; return 0.0; }
    if (dt <= 0.0) return k->vv;
    if (k->zw2 * dt > 80.0) { k->vy = u; k->vv = 0.0; k->vinit = 1; return 0.0; }  /* as LowPassDifferentiator */
    const int64_t n = (int64_t)(k->wc * dt / 0.25) + 1;
    const double h = dt / (double)n;
    double y = k->vy, v = k->vv;
    for (int64_t i = 0; i < n; ++i) { v += h * (k->wc2 * (u - y) - k->zw2 * v); y += h * v; }
    k->vy = y; k->vv = v;
    return v;
}

static double stride_s(const StepObject *k) { return k->has_median ? k->median : k->def_stride; }

static void stride_update(StepObject *k, double t, double grf)
{
    if (!k->armed) { if (grf < 0.5 * k->thr) k->armed = 1; return; }
    if (grf < k->thr) return;
    k->armed = 0;
    if (k->has_strike) {
        const double stride = t - k->last_strike;
        if (stride < k->min_stride) return;
        if (stride < 3.0 * stride_s(k) + 1.0) {
            if (k->nstr < 3) k->strides[k->nstr++] = stride;
            else { k->strides[0] = k->strides[1]; k->strides[1] = k->strides[2]; k->strides[2] = stride; }
            double a[3]; int n = k->nstr;
            for (int i = 0; i < n; ++i) a[i] = k->strides[i];
            for (int i = 1; i < n; ++i) for (int j = i; j > 0 && a[j] < a[j - 1]; --j) {
                double x = a[j]; a[j] = a[j - 1]; a[j - 1] = x; }
            k->median = a[n / 2]; k->has_median = 1;
        }
    }
    k->last_strike = t; k->has_strike = 1;
}

static double mirror(StepObject *k, double t, double v, double lag)
{
    int tail = (k->mhead + k->mlen) % MIRROR_CAP;
    k->mt[tail] = t; k->mv[tail] = v; k->mlen += 1;
    if (k->mlen > 8192) { k->mhead = (k->mhead + 1) % MIRROR_CAP; k->mlen -= 1; }
    const double q = t - lag;
    if (k->mt[k->mhead] > q) return 0.0;
    while (k->mlen > 1 && k->mt[(k->mhead + 1) % MIRROR_CAP] <= q) { k->mhead = (k->mhead + 1) % MIRROR_CAP; k->mlen -= 1; }
    return k->mv[k->mhead];
}

static int setattr_steal(PyObject *o, PyObject *name, PyObject *v)
{
    if (v == NULL) return -1;
    int r = PyObject_SetAttr(o, name, v);
    Py_DECREF(v);
    return r;
}

/* consume completed sample slot j (device.loop.Controller._consume_sample): returns 0, -1 on error */
static int consume(StepObject *k, int j, PyObject *now, int64_t now_ns, PyObject *ev, PyObject *ctl)
{
    const double *e = k->samples + 16 * j;
    const int32_t sid = (int32_t)e[0];
    const int mask = (int)e[1];
    const int cnt = (int)e[15];
    /* which SI names are present (device.rx_kernel.si_names) */
    int present[NSI] = {0};
    present[0] = 1;
    if (mask & 2) present[1] = 1;
    if (mask & 4) present[2] = present[3] = present[4] = 1;
    present[5] = present[6] = present[7] = 1;
    if (mask & 16) present[8] = present[9] = present[10] = 1;
    double v[NSI];
    int m = 2;
    for (int i = 0; i < 11; ++i) if (present[i]) v[i] = e[m++]; else v[i] = 0.0;
    if (m - 2 != cnt) { PyErr_SetString(PyExc_RuntimeError, "step kernel: SI count mismatch"); return -1; }
    const double dt = advance_time(k, sid, now_ns);
    const double t = k->t_s;
    const double angle = v[0];
    const double vel = vel_update(k, angle, dt);
    v[11] = vel; present[11] = 1;
    const double bw = k->bw;
    const double grf_r = v[7] / bw;
    stride_update(k, t, grf_r);
    double grf_l;
    if (k->left_mode == 2) {
        if (!present[10]) { PyErr_SetObject(PyExc_KeyError, k->si_key[10]); return -1; }
        grf_l = v[10] / bw;
    } else if (k->left_mode == 1) {
        grf_l = mirror(k, t, grf_r, 0.5 * stride_s(k));
    } else {
        grf_l = 0.0;
    }
    double raw[8] = {angle, vel, angle, vel, grf_r, 0.0, grf_l, 0.0};
    double obs[8];
    if (k->identity) { for (int i = 0; i < 8; ++i) obs[i] = raw[i]; }
    else { for (int i = 0; i < 8; ++i) obs[i] = k->aff_s[i] * raw[i] + k->aff_o[i]; }
    /* the si dict, in the Python path's key order */
    PyObject *si = PyDict_New();
    if (si == NULL) return -1;
    for (int i = 0; i < NSI; ++i) {
        if (!present[i]) continue;
        PyObject *f = PyFloat_FromDouble(v[i]);
        if (f == NULL || PyDict_SetItem(si, k->si_key[i], f) < 0) { Py_XDECREF(f); Py_DECREF(si); return -1; }
        Py_DECREF(f);
    }
    PyObject *ol = PyList_New(8);
    if (ol == NULL) { Py_DECREF(si); return -1; }
    for (int i = 0; i < 8; ++i) {
        PyObject *f = PyFloat_FromDouble(obs[i]);
        if (f == NULL) { Py_DECREF(si); Py_DECREF(ol); return -1; }
        PyList_SET_ITEM(ol, i, f);
    }
    PyObject *pl;
    if (k->delay_mode == 1) {
        double p[8];
        for (int i = 0; i < 8; ++i) p[i] = obs[i];
        p[0] = k->ss_as * obs[0] + k->ss_ab;
        p[2] = k->ss_as * obs[2] + k->ss_ab;
        p[4] = k->ss_gs * obs[4] + k->ss_gb;
        p[6] = k->ss_gs * obs[6] + k->ss_gb;
        pl = PyList_New(8);
        if (pl == NULL) { Py_DECREF(si); Py_DECREF(ol); return -1; }
        for (int i = 0; i < 8; ++i) {
            PyObject *f = PyFloat_FromDouble(p[i]);
            if (f == NULL) { Py_DECREF(si); Py_DECREF(ol); Py_DECREF(pl); return -1; }
            PyList_SET_ITEM(pl, i, f);
        }
    } else {
        pl = ol; Py_INCREF(pl);
    }
    Py_XSETREF(k->last_si, si);
    Py_XSETREF(k->last_obs, ol);
    Py_XSETREF(k->last_pol, pl);
    for (int i = 0; i < NSI; ++i) { k->last_si_v[i] = v[i]; k->last_si_present[i] = present[i]; }
    if (ev != Py_None) {
        PyObject *sido = PyLong_FromLong(sid);
        if (sido == NULL) return -1;
        PyObject *tup = PyTuple_Pack(4, k->t_sensors, now, sido, si);
        Py_DECREF(sido);
        if (tup == NULL) return -1;
        int r = PyList_Append(ev, tup);
        Py_DECREF(tup);
        if (r < 0) return -1;
    }
    /* StuckEncoderDetector.update(t_ns, angle, grf_r_total) */
    const double g = v[7];
    if (!(k->st_has && angle == k->st_angle)) {
        k->st_has = 1; k->st_angle = angle; k->st_since = now_ns; k->st_lo = k->st_hi = g;
    } else {
        if (g < k->st_lo) k->st_lo = g; else if (g > k->st_hi) k->st_hi = g;
        const int64_t held = now_ns - k->st_since;
        const double change = (k->st_hi - k->st_lo) / k->st_bw;
        if (held >= k->st_window && change > k->st_change) {
            PyObject *reason = PyObject_CallFunction(k->stuck_fmt, "dLd", angle, (long long)held, change);
            if (setattr_steal(ctl, k->a_stuck, reason) < 0) return -1;
        }
    }
    return 0;
}

/* after the samples of a call: the controller's attributes (as _consume_sample leaves them) */
static int publish(StepObject *k, PyObject *now, PyObject *ctl, PyObject *inp, int nsamp)
{
    if (PyObject_SetAttr(ctl, k->a_obs, k->last_obs) < 0) return -1;
    if (PyObject_SetAttr(ctl, k->a_pol, k->last_pol) < 0) return -1;
    if (setattr_steal(ctl, k->a_sid, PyLong_FromLong(k->last_id)) < 0) return -1;
    PyObject *n = PyObject_GetAttr(ctl, k->a_samples);
    if (n == NULL) return -1;
    PyObject *add = PyLong_FromLong(nsamp);
    if (add == NULL) { Py_DECREF(n); return -1; }
    PyObject *sum = PyNumber_Add(n, add);
    Py_DECREF(n); Py_DECREF(add);
    if (setattr_steal(ctl, k->a_samples, sum) < 0) return -1;
    if (PyObject_SetAttr(k->observation, k->a_si, k->last_si) < 0) return -1;
    if (PyObject_SetAttr(k->observation, k->a_values, k->last_obs) < 0) return -1;
    if (setattr_steal(k->observation, k->a_t_s, PyFloat_FromDouble(k->t_s)) < 0) return -1;
    if (PyObject_SetAttr(inp, k->a_last_sample, now) < 0) return -1;
    return 0;
}

/* Controller._check on the newest sample, fast path only: 1 = all finite and inside the limits (the
   inputs cleared and the /observation event appended here), 0 = let the Python _check decide */
static int check(StepObject *k, PyObject *inp, PyObject *ev)
{
    double sum = 0.0;
    for (int i = 0; i < NSI; ++i) if (k->last_si_present[i]) sum += k->last_si_v[i];
    if (!isfinite(sum)) return 0;
    double psum = 0.0, obs[8], pol[8];
    for (int i = 0; i < 8; ++i) {
        obs[i] = PyFloat_AS_DOUBLE(PyList_GET_ITEM(k->last_obs, i));
        pol[i] = PyFloat_AS_DOUBLE(PyList_GET_ITEM(k->last_pol, i));
        psum += pol[i];
    }
    if (!isfinite(psum)) return 0;
    for (int q = 0; q < k->n_obs_lim; ++q) {
        const double x = obs[k->obs_lim_i[q]];
        if (!(k->obs_lim_lo[q] <= x && x <= k->obs_lim_hi[q])) return 0;
    }
    for (int q = 0; q < k->n_si_lim; ++q) {
        const int i = k->si_lim_i[q];
        if (!k->last_si_present[i]) continue;
        const double x = k->last_si_v[i];
        if (!(k->si_lim_lo[q] <= x && x <= k->si_lim_hi[q])) return 0;
    }
    if (PyObject_SetAttr(inp, k->a_non_finite, Py_None) < 0) return -1;
    if (PyObject_SetAttr(inp, k->a_out_of_range, Py_None) < 0) return -1;
    if (ev != Py_None) {
        PyObject *sido = PyLong_FromLong(k->last_id);
        if (sido == NULL) return -1;
        PyObject *pt = PyList_AsTuple(k->last_pol);
        if (pt == NULL) { Py_DECREF(sido); return -1; }
        PyObject *tup = PyTuple_Pack(4, k->t_obs, sido, k->last_obs, pt);
        Py_DECREF(sido); Py_DECREF(pt);
        if (tup == NULL) return -1;
        int r = PyList_Append(ev, tup);
        Py_DECREF(tup);
        if (r < 0) return -1;
    }
    return 1;
}

/* ------------------------------------------------------------------ Python methods */

static int take_frame(StepObject *k, PyObject *msg, int i, PyObject **data_out, PyObject **arb_out)
{
    /* fills ids[i] / data[8 i..]; 0xFFFF when the frame is not the kernel's; new refs to data and id */
    k->ids[i] = 0xFFFF;
    memset(k->data + 8 * i, 0, 8);
    PyObject *arb = PyObject_GetAttr(msg, k->a_arb);
    if (arb == NULL) return -1;
    PyObject *data = PyObject_GetAttr(msg, k->a_data);
    if (data == NULL) { Py_DECREF(arb); return -1; }
    *data_out = data; *arb_out = arb;
    PyObject *x = PyObject_GetAttr(msg, k->a_err);
    if (x == NULL) return -1;
    int err = PyObject_IsTrue(x); Py_DECREF(x);
    if (err < 0) return -1;
    x = PyObject_GetAttr(msg, k->a_ext);
    if (x == NULL) return -1;
    int ext = PyObject_IsTrue(x); Py_DECREF(x);
    if (ext < 0) return -1;
    if (err || ext) return 0;
    /* an id of another integer type (numpy.int64, ...) is taken as the Python path takes it */
    PyObject *idx = PyLong_Check(arb) ? Py_NewRef(arb) : PyNumber_Index(arb);
    if (idx == NULL) { PyErr_Clear(); return 0; }
    int overflow = 0;
    long id = PyLong_AsLongAndOverflow(idx, &overflow);
    Py_DECREF(idx);
    if (overflow || id < 0 || id >= 2048) return 0;
    const char *buf = NULL; Py_ssize_t len = -1;
    if (PyBytes_CheckExact(data)) { buf = PyBytes_AS_STRING(data); len = PyBytes_GET_SIZE(data); }
    else if (PyByteArray_CheckExact(data)) { buf = PyByteArray_AS_STRING(data); len = PyByteArray_GET_SIZE(data); }
    else if (PyObject_CheckBuffer(data)) {  /* any other bytes-like payload (as b"".join takes it) */
        Py_buffer view;
        if (PyObject_GetBuffer(data, &view, PyBUF_SIMPLE) < 0) { PyErr_Clear(); return 0; }
        if (view.len == 8) { memcpy(k->data + 8 * i, view.buf, 8); k->ids[i] = (uint16_t)id; }
        PyBuffer_Release(&view);
        return 0;
    }
    if (len != 8) return 0;
    memcpy(k->data + 8 * i, buf, 8);
    k->ids[i] = (uint16_t)id;
    return 0;
}

/* payload signal q of frame slot `slot` in data d, DBC-scaled (as rx_batch and the Python decoder) */
static double signal_value(const rx_state *s, int slot, int q, const uint8_t *d)
{
    const frame_spec *fs = &s->fr[slot];
    uint64_t w = 0;
    for (int j = 7; j >= 0; --j) w = (w << 8) | d[j];
    const int ln = fs->len[q];
    uint64_t raw = (w >> fs->start[q]) & ((ln >= 64) ? ~0ULL : ((1ULL << ln) - 1));
    int64_t v = (int64_t)raw;
    if (fs->sgn[q] && (raw >> (ln - 1)) & 1) v -= (int64_t)1 << ln;
    double x = (double)v;
    if (fs->has_f[q]) x = x * fs->f[q];
    if (fs->has_o[q]) x = x + fs->o[q];
    return x;
}

/* a good non-sensor contract frame i (Controller._other_frame): MCU_STATUS -> the MCU health inputs,
   another node's PC_CONTROL with EStop -> the e-stop request; others are only logged */
static int other_frame(StepObject *k, int i, PyObject *now, int64_t now_ns, PyObject *ctl, PyObject *inp)
{
    const int id = k->ids[i];
    const uint8_t *d = k->data + 8 * i;
    const int slot = k->s->slot_of_id[id];
    if (id == k->id_status) {
        const long state = (long)signal_value(k->s, slot, k->q_state, d);
        if (state == 4) {
            PyObject *until = PyObject_GetAttr(ctl, k->a_ignore);
            if (until == NULL) return -1;
            const int64_t u = PyLong_AsLongLong(until);
            Py_DECREF(until);
            if (u == -1 && PyErr_Occurred()) return -1;
            if (now_ns < u) return 0;  /* sent before the MCU saw our ResetFault pulse */
        }
        const long reset = (long)signal_value(k->s, slot, k->q_reset, d);
        if (PyObject_SetAttr(inp, k->a_last_status, now) < 0) return -1;
        if (setattr_steal(inp, k->a_mcu_state, PyLong_FromLong(state)) < 0) return -1;
        if (setattr_steal(inp, k->a_mcu_reset, PyLong_FromLong(reset)) < 0) return -1;
    } else if (id == k->id_pcctl && k->q_estop >= 0) {
        if (signal_value(k->s, slot, k->q_estop, d) >= 0.5 && PyObject_SetAttr(ctl, k->a_estop_req, Py_True) < 0)
            return -1;
    }
    return 0;
}

/* after ids / data are filled: the receive kernel, then (fast path) events, samples, check */
static PyObject *finish(StepObject *k, Py_ssize_t n, int simple, PyObject **arbs, PyObject **datas, PyObject *now,
                        int64_t now_ns, PyObject *ev, PyObject *ctl, PyObject *inp)
{
    const int r = rx_batch(k->s, (int)n, k->ids, k->data, k->codes, k->samples);
    if (!simple) return PyLong_FromLong(-1);
    int nsamp = r & 255;
    if (r >= 256) {  /* special frames, or >= 256 samples (r = nsamp + 256 * special is then ambiguous) */
        nsamp = 0;   /* so count the samples from the per-frame codes (the completing frame holds its number) */
        for (Py_ssize_t i = 0; i < n; ++i) {
            const int c = k->codes[i] & 0xFFFF;
            if (c != 0 && c != 1) return PyLong_FromLong(-1);  /* only good non-sensor contract frames: ours */
            const int sn = (int)((uint32_t)k->codes[i] >> 16);
            if (sn > nsamp) nsamp = sn;
        }
    }
    int pos = 0;
    for (int j = 0; j < nsamp; ++j) {
        const int upto = (int)k->samples[16 * j + 14] + 1;
        for (; pos < upto; ++pos) {
            if (ev != Py_None) {
                PyObject *tup = PyTuple_Pack(4, k->t_rx, arbs[pos], datas[pos], Py_None);
                if (tup == NULL || PyList_Append(ev, tup) < 0) { Py_XDECREF(tup); return NULL; }
                Py_DECREF(tup);
            }
            if ((k->codes[pos] & 0xFFFF) == 1 && other_frame(k, (int)pos, now, now_ns, ctl, inp) < 0) return NULL;
        }
        if (consume(k, j, now, now_ns, ev, ctl) < 0) return NULL;
    }
    for (; pos < n; ++pos) {
        if (ev != Py_None) {
            PyObject *tup = PyTuple_Pack(4, k->t_rx, arbs[pos], datas[pos], Py_None);
            if (tup == NULL || PyList_Append(ev, tup) < 0) { Py_XDECREF(tup); return NULL; }
            Py_DECREF(tup);
        }
        if ((k->codes[pos] & 0xFFFF) == 1 && other_frame(k, (int)pos, now, now_ns, ctl, inp) < 0) return NULL;
    }
    int need_py = 0;
    if (nsamp > 0) {
        if (publish(k, now, ctl, inp, nsamp) < 0) return NULL;
        int c = check(k, inp, ev);
        if (c < 0) return NULL;
        need_py = !c;
    }
    return PyLong_FromLong(2 * nsamp + need_py);
}

static int common_args(StepObject *k, PyObject *const *args, int64_t *now_ns)
{
    PyObject *ev = args[2];
    if (ev != Py_None && !PyList_CheckExact(ev)) { PyErr_SetString(PyExc_TypeError, "ev must be a list or None"); return -1; }
    *now_ns = PyLong_AsLongLong(args[1]);
    if (*now_ns == -1 && PyErr_Occurred()) return -1;
    return 0;
}

/* drain(frames, now_ns, ev, ctl, inp) -> int
   >= 0: everything done here; 2 * samples + 1 when the Python _check must decide (else + 0)
   -1: some frame needs the Python walk of the result codes (`codes`, `consume`) */
static PyObject *Step_drain(StepObject *k, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 5 || !PyList_CheckExact(args[0]) || !PyLong_CheckExact(args[1])) {
        PyErr_SetString(PyExc_TypeError, "drain(frames: list, now_ns: int, ev, ctl, inp)");
        return NULL;
    }
    int64_t now_ns;
    if (common_args(k, args, &now_ns) < 0) return NULL;
    PyObject *frames = args[0];
    const Py_ssize_t n = PyList_GET_SIZE(frames);
    if (n > k->max_frames) { PyErr_Format(PyExc_ValueError, "step kernel: %zd frames, at most %d", n, k->max_frames); return NULL; }
    PyObject *datas[n > 0 ? n : 1], *arbs[n > 0 ? n : 1];
    Py_ssize_t got = 0;
    int simple = 1;
    PyObject *result = NULL;
    for (; got < n; ++got) {
        datas[got] = arbs[got] = NULL;
        if (take_frame(k, PyList_GET_ITEM(frames, got), (int)got, &datas[got], &arbs[got]) < 0) {
            got += datas[got] != NULL;
            goto done;
        }
        if (k->ids[got] == 0xFFFF) simple = 0;
    }
    result = finish(k, n, simple, arbs, datas, args[1], now_ns, args[2], args[3], args[4]);
done:
    for (Py_ssize_t i = 0; i < got; ++i) { Py_XDECREF(datas[i]); Py_XDECREF(arbs[i]); }
    return result;
}

/* drain_records(records: bytes, now_ns, ev, ctl, inp) -> int: `drain` on afo-local wire records
   (device.localbus.RECORD, 24 bytes: timestamp, id, flags, dlc, data; drain_records checked that flags
   are 0 and dlc 8). -2: an id outside 0..2047, nothing done (the caller takes the frames another way);
   else as `drain` (for -1 the caller walks `codes` with localbus.LocalCanBus.frames_of(records)). */
static PyObject *Step_drain_records(StepObject *k, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 5 || !PyBytes_CheckExact(args[0]) || !PyLong_CheckExact(args[1])) {
        PyErr_SetString(PyExc_TypeError, "drain_records(records: bytes, now_ns: int, ev, ctl, inp)");
        return NULL;
    }
    int64_t now_ns;
    if (common_args(k, args, &now_ns) < 0) return NULL;
    const Py_ssize_t len = PyBytes_GET_SIZE(args[0]);
    if (len % 24) { PyErr_SetString(PyExc_ValueError, "drain_records: whole 24-byte records expected"); return NULL; }
    const Py_ssize_t n = len / 24;
    if (n > k->max_frames) { PyErr_Format(PyExc_ValueError, "step kernel: %zd frames, at most %d", n, k->max_frames); return NULL; }
    const uint8_t *rec = (const uint8_t *)PyBytes_AS_STRING(args[0]);
    for (Py_ssize_t i = 0; i < n; ++i) {
        const uint8_t *r = rec + 24 * i;
        const uint32_t id = (uint32_t)r[8] | ((uint32_t)r[9] << 8) | ((uint32_t)r[10] << 16) | ((uint32_t)r[11] << 24);
        if (id >= 2048 || r[12] != 0 || r[13] != 8) return PyLong_FromLong(-2);
        k->ids[i] = (uint16_t)id;
        memcpy(k->data + 8 * i, r + 16, 8);
    }
    PyObject *ev = args[2];
    PyObject *datas[n > 0 ? n : 1], *arbs[n > 0 ? n : 1];
    Py_ssize_t got = 0;
    PyObject *result = NULL;
    if (ev != Py_None) {  /* the /can/rx events hold the payload and id objects, as RxFrame has them */
        for (; got < n; ++got) {
            arbs[got] = PyLong_FromLong(k->ids[got]);
            datas[got] = PyBytes_FromStringAndSize((const char *)rec + 24 * got + 16, 8);
            if (arbs[got] == NULL || datas[got] == NULL) { ++got; goto done; }
        }
    }
    result = finish(k, n, 1, arbs, datas, args[1], now_ns, ev, args[3], args[4]);
done:
    for (Py_ssize_t i = 0; i < got; ++i) { Py_XDECREF(datas[i]); Py_XDECREF(arbs[i]); }
    return result;
}

/* consume(j, now_ns, ev, ctl, inp): completed sample slot j of the last drain (the Python walk) */
static PyObject *Step_consume(StepObject *k, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 5 || !PyLong_CheckExact(args[0]) || !PyLong_CheckExact(args[1])) {
        PyErr_SetString(PyExc_TypeError, "consume(j: int, now_ns: int, ev, ctl, inp)");
        return NULL;
    }
    const long j = PyLong_AsLong(args[0]);
    if (j < 0 || j >= k->max_frames) { PyErr_SetString(PyExc_IndexError, "sample slot out of range"); return NULL; }
    const int64_t now_ns = PyLong_AsLongLong(args[1]);
    if (now_ns == -1 && PyErr_Occurred()) return NULL;
    if (consume(k, (int)j, args[1], now_ns, args[2], args[3]) < 0) return NULL;
    if (publish(k, args[1], args[3], args[4], 1) < 0) return NULL;
    return PyLong_FromLong(k->last_id);
}

static PyObject *Step_codes(StepObject *k, PyObject *arg)
{
    const long n = PyLong_AsLong(arg);
    if (n == -1 && PyErr_Occurred()) return NULL;
    if (n < 0 || n > k->max_frames) { PyErr_SetString(PyExc_ValueError, "codes: n out of range"); return NULL; }
    PyObject *t = PyTuple_New(n);
    if (t == NULL) return NULL;
    for (long i = 0; i < n; ++i) {
        PyObject *c = PyLong_FromLong(k->codes[i]);
        if (c == NULL) { Py_DECREF(t); return NULL; }
        PyTuple_SET_ITEM(t, i, c);
    }
    return t;
}

static PyMethodDef Step_methods[] = {
    {"drain", (PyCFunction)(void (*)(void))Step_drain, METH_FASTCALL, "one drain: see device/step_kernel.py"},
    {"drain_records", (PyCFunction)(void (*)(void))Step_drain_records, METH_FASTCALL, "one drain of afo-local records"},
    {"consume", (PyCFunction)(void (*)(void))Step_consume, METH_FASTCALL, "consume a completed sample slot"},
    {"codes", (PyCFunction)Step_codes, METH_O, "the first n result codes of the last drain"},
    {NULL, NULL, 0, NULL}
};

static PyTypeObject StepType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "afo_step.Step",
    .tp_basicsize = sizeof(StepObject),
    .tp_dealloc = (destructor)Step_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_methods = Step_methods,
};

static int seq_doubles(PyObject *seq, double *out, int n, const char *what)
{
    PyObject *f = PySequence_Fast(seq, what);
    if (f == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(f) != n) { PyErr_Format(PyExc_ValueError, "%s: %d values expected", what, n); Py_DECREF(f); return -1; }
    for (int i = 0; i < n; ++i) {
        out[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(f, i));
        if (out[i] == -1.0 && PyErr_Occurred()) { Py_DECREF(f); return -1; }
    }
    Py_DECREF(f);
    return 0;
}

/* new(owner, state_addr, max_frames, observation, stuck_fmt, params: 27 floats, affine: 16 floats,
       obs_limits: [(i, lo, hi)], si_limits: [(i, lo, hi)], si_names: tuple of 12 str) */
static PyObject *mod_new(PyObject *self, PyObject *args)
{
    PyObject *owner, *observation, *stuck_fmt, *params, *affine, *obs_lim, *si_lim, *names;
    unsigned long long addr; int max_frames;
    if (!PyArg_ParseTuple(args, "OKiOOOOOOO", &owner, &addr, &max_frames, &observation, &stuck_fmt, &params,
                          &affine, &obs_lim, &si_lim, &names)) return NULL;
    if (max_frames < 1 || max_frames > 65535) { PyErr_SetString(PyExc_ValueError, "max_frames out of range"); return NULL; }
    double p[27], a[16];
    if (seq_doubles(params, p, 27, "params") < 0 || seq_doubles(affine, a, 16, "affine") < 0) return NULL;
    StepObject *k = PyObject_New(StepObject, &StepType);
    if (k == NULL) return NULL;
    char *base = (char *)&k->s;
    memset(base, 0, sizeof(StepObject) - offsetof(StepObject, s));
    k->s = (rx_state *)(uintptr_t)addr;
    Py_INCREF(owner); k->owner = owner;
    Py_INCREF(observation); k->observation = observation;
    Py_INCREF(stuck_fmt); k->stuck_fmt = stuck_fmt;
    k->max_frames = max_frames;
    k->ids = PyMem_Calloc(max_frames, sizeof(uint16_t));
    k->data = PyMem_Calloc(max_frames, 8);
    k->codes = PyMem_Calloc(max_frames, sizeof(int32_t));
    k->samples = PyMem_Calloc((size_t)max_frames * 16, sizeof(double));
    k->mt = PyMem_Calloc(MIRROR_CAP, sizeof(double));
    k->mv = PyMem_Calloc(MIRROR_CAP, sizeof(double));
    if (!k->ids || !k->data || !k->codes || !k->samples || !k->mt || !k->mv) { Py_DECREF(k); return PyErr_NoMemory(); }
    k->has_mcu_dt = p[0] != 0.0; k->mcu_dt = p[1]; k->nominal_dt = p[2];
    k->wc = p[3]; k->wc2 = p[4]; k->zw2 = p[5];
    k->thr = p[6]; k->def_stride = p[7]; k->min_stride = p[8];
    k->left_mode = (int)p[9]; k->bw = p[10]; k->identity = p[11] != 0.0;
    k->delay_mode = (int)p[12]; k->ss_as = p[13]; k->ss_ab = p[14]; k->ss_gs = p[15]; k->ss_gb = p[16];
    k->st_bw = p[17]; k->st_window = (int64_t)p[18]; k->st_change = p[19];
    k->id_status = (int)p[22]; k->q_state = (int)p[23]; k->q_reset = (int)p[24];
    k->id_pcctl = (int)p[25]; k->q_estop = (int)p[26];
    for (int i = 0; i < 8; ++i) { k->aff_s[i] = a[2 * i]; k->aff_o[i] = a[2 * i + 1]; }
    PyObject *lims[2] = {obs_lim, si_lim};
    for (int w = 0; w < 2; ++w) {
        PyObject *f = PySequence_Fast(lims[w], "limits");
        if (f == NULL) { Py_DECREF(k); return NULL; }
        const Py_ssize_t m = PySequence_Fast_GET_SIZE(f);
        if (m > (w == 0 ? 8 : NSI)) { Py_DECREF(f); Py_DECREF(k); PyErr_SetString(PyExc_ValueError, "too many limits"); return NULL; }
        for (Py_ssize_t q = 0; q < m; ++q) {
            int i; double lo, hi;
            if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(f, q), "idd", &i, &lo, &hi)) { Py_DECREF(f); Py_DECREF(k); return NULL; }
            if (i < 0 || i >= (w == 0 ? 8 : NSI)) { Py_DECREF(f); Py_DECREF(k); PyErr_SetString(PyExc_ValueError, "limit index"); return NULL; }
            if (w == 0) { k->obs_lim_i[q] = i; k->obs_lim_lo[q] = lo; k->obs_lim_hi[q] = hi; }
            else { k->si_lim_i[q] = i; k->si_lim_lo[q] = lo; k->si_lim_hi[q] = hi; }
        }
        if (w == 0) k->n_obs_lim = (int)m; else k->n_si_lim = (int)m;
        Py_DECREF(f);
    }
    if (!PyTuple_CheckExact(names) || PyTuple_GET_SIZE(names) != NSI) {
        Py_DECREF(k); PyErr_SetString(PyExc_ValueError, "si_names: a tuple of 12 names"); return NULL; }
    for (int i = 0; i < NSI; ++i) { k->si_key[i] = PyTuple_GET_ITEM(names, i); Py_INCREF(k->si_key[i]); }
#define INTERN(field, text) if ((k->field = PyUnicode_InternFromString(text)) == NULL) { Py_DECREF(k); return NULL; }
    INTERN(t_rx, "/can/rx") INTERN(t_sensors, "/sensors") INTERN(t_obs, "/observation")
    INTERN(a_obs, "obs") INTERN(a_pol, "obs_policy") INTERN(a_sid, "sample_id") INTERN(a_samples, "samples")
    INTERN(a_si, "si") INTERN(a_values, "values") INTERN(a_t_s, "t_s") INTERN(a_last_sample, "last_sample_ns")
    INTERN(a_stuck, "_stuck_reason") INTERN(a_non_finite, "non_finite") INTERN(a_out_of_range, "out_of_range")
    INTERN(a_ignore, "_ignore_mcu_fault_until") INTERN(a_last_status, "last_mcu_status_ns")
    INTERN(a_mcu_state, "mcu_state") INTERN(a_mcu_reset, "mcu_reset_count") INTERN(a_estop_req, "_estop_request")
    INTERN(a_arb, "arbitration_id") INTERN(a_data, "data") INTERN(a_err, "is_error_frame") INTERN(a_ext, "is_extended_id")
#undef INTERN
    return (PyObject *)k;
}

static PyObject *mod_state_size(PyObject *self, PyObject *noargs) { return PyLong_FromLong(rx_state_size()); }

/* send_record(fds: tuple, arb: int, data: bytes, t: float) -> None | list: one afo-local wire record
   (device.localbus.RECORD: t, arb, flags 0, dlc 8, data) written to every fd with one non-blocking
   send each. None: every fd took it whole; else [(index, bytes_sent, errno, record)] for the others
   (the caller applies the bus's partial-write and drop rules). */
static PyObject *mod_send_record(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 4 || !PyTuple_CheckExact(args[0]) || !PyLong_CheckExact(args[1]) || !PyBytes_CheckExact(args[2])
        || PyBytes_GET_SIZE(args[2]) != 8) {
        PyErr_SetString(PyExc_TypeError, "send_record(fds: tuple, arb: int, data: 8 bytes, t: float)");
        return NULL;
    }
    const unsigned long arb = PyLong_AsUnsignedLong(args[1]);
    if (arb == (unsigned long)-1 && PyErr_Occurred()) return NULL;
    if (arb > 0xFFFFFFFFUL) { PyErr_SetString(PyExc_ValueError, "arbitration id beyond 32 bits"); return NULL; }
    const double t = PyFloat_AsDouble(args[3]);
    if (t == -1.0 && PyErr_Occurred()) return NULL;
    uint8_t rec[24];
    memcpy(rec, &t, 8);  /* little-endian machine (the struct '<d' layout): checked at load */
    rec[8] = arb & 0xFF; rec[9] = (arb >> 8) & 0xFF; rec[10] = (arb >> 16) & 0xFF; rec[11] = (arb >> 24) & 0xFF;
    rec[12] = 0; rec[13] = 8; rec[14] = 0; rec[15] = 0;
    memcpy(rec + 16, PyBytes_AS_STRING(args[2]), 8);
    PyObject *bad = NULL;
    const Py_ssize_t nfd = PyTuple_GET_SIZE(args[0]);
    for (Py_ssize_t i = 0; i < nfd; ++i) {
        const int fd = (int)PyLong_AsLong(PyTuple_GET_ITEM(args[0], i));
        if (fd == -1 && PyErr_Occurred()) { Py_XDECREF(bad); return NULL; }
        ssize_t k;
        do { k = send(fd, rec, 24, MSG_DONTWAIT | MSG_NOSIGNAL); } while (k < 0 && errno == EINTR);
        if (k == 24) continue;
        const int e = k < 0 ? errno : 0;  /* read before any allocation can change it */
        if (bad == NULL && (bad = PyList_New(0)) == NULL) return NULL;
        PyObject *item = Py_BuildValue("(nniy#)", i, (Py_ssize_t)(k < 0 ? 0 : k), e,
                                       (const char *)rec, (Py_ssize_t)24);
        if (item == NULL || PyList_Append(bad, item) < 0) { Py_XDECREF(item); Py_DECREF(bad); return NULL; }
        Py_DECREF(item);
    }
    if (bad == NULL) Py_RETURN_NONE;
    return bad;
}

static PyMethodDef mod_methods[] = {
    {"new", mod_new, METH_VARARGS, "a Step kernel (see device/step_kernel.py)"},
    {"state_size", mod_state_size, METH_NOARGS, "sizeof(rx_state)"},
    {"send_record", (PyCFunction)(void (*)(void))mod_send_record, METH_FASTCALL, "one afo-local record to fds"},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "afo_step", NULL, -1, mod_methods};

PyMODINIT_FUNC PyInit_afo_step(void)
{
    if (PyType_Ready(&StepType) < 0) return NULL;
    return PyModule_Create(&moddef);
}
"""

_MOD: Any = None
_ERROR: Optional[str] = None


def _load() -> Any:
    global _MOD, _ERROR
    if _MOD is not None or _ERROR is not None:
        return _MOD
    if os.environ.get("AFO_DEVICE_KERNEL", "auto").lower() == "python":
        _ERROR = "disabled by AFO_DEVICE_KERNEL=python"
        return None
    include = sysconfig.get_paths().get("include")
    if not include or not (Path(include) / "Python.h").is_file():
        _ERROR = f"no Python headers (Python.h not found in {include})"
        return None
    try:
        import ctypes

        from device.rx_kernel import _State

        path = build_library(MODULE, _EXT, (*RX_CFLAGS, f"-I{include}"), _cache_dir())
        loader = importlib.machinery.ExtensionFileLoader(MODULE, str(path))
        spec = importlib.util.spec_from_file_location(MODULE, str(path), loader=loader)
        mod = importlib.util.module_from_spec(spec)
        loader.exec_module(mod)
        if sys.byteorder != "little":
            raise RuntimeError("the step kernel writes little-endian wire records: big-endian host")
        if mod.state_size() != ctypes.sizeof(_State):
            raise RuntimeError(f"rx_state layout mismatch ({mod.state_size()} vs {ctypes.sizeof(_State)} bytes)")
        _MOD = mod
    except (OSError, RuntimeError, ImportError, subprocess.SubprocessError) as exc:
        _ERROR = build_error(exc)
    return _MOD


def available() -> bool:
    """Whether the fused step kernel is built and loaded here."""
    return _load() is not None


def unavailable_reason() -> Optional[str]:
    """Why the fused kernel is not used (None when it is)."""
    _load()
    return _ERROR


#: SI names in the kernel's order: `device.rx_kernel.SI_NAMES`, then the derived orthosis velocity
KERNEL_SI_NAMES = (*SI_NAMES, "orthosis_velocity")


def supports(config) -> Optional[str]:
    """Why the fused kernel cannot run this config (None when it can): predictive delay modes keep
    the `device.rx_kernel` path."""
    if config.delay.mode not in ("none", "scale_shift"):
        return f"delay.mode {config.delay.mode!r} (the fused kernel does 'none' and 'scale_shift')"
    return None


class StepKernel:
    """The fused kernel bound to one controller's receive kernel (`device.rx_kernel.RxKernel`, whose
    state it shares), observation builder, delay compensation, stuck-encoder rule and sensor limits.

    ``drain(frames, now_ns, ev, ctl, inp) -> int`` and ``consume(j, now_ns, ev, ctl, inp)``,
    ``codes(n)``: see the module docstring; ``run`` / ``read_sample`` / ``reset`` / the statistics are
    the receive kernel's."""

    @staticmethod
    def _other_frames(codec) -> list[float]:
        """MCU_STATUS id and the payload indices of McuState and ResetCount, PC_CONTROL id and of EStop
        (-1: none), in the receive kernel's payload order (the DBC's signals without the E2E header)."""
        from device.protocol.layout import HEADER_NAMES

        def payload(name: str) -> list[str]:
            return [sg.name for sg in codec.frame(name).signals if sg.name not in HEADER_NAMES]

        st, pc = payload("MCU_STATUS"), payload("PC_CONTROL")
        return [float(codec.frame_id("MCU_STATUS")), float(st.index("McuState")), float(st.index("ResetCount")),
                float(codec.frame_id("PC_CONTROL")), float(pc.index("EStop") if "EStop" in pc else -1)]

    def __init__(self, rx, config, observation, delay, stuck, obs_limits, si_limits: dict, codec) -> None:
        from device.delay import NoCompensation, ScaleShift
        from device.plausibility import stuck_reason

        mod = _load()
        if mod is None:
            raise RuntimeError(f"fused step kernel unavailable: {_ERROR}")
        why = supports(config)
        if why is not None:
            raise ValueError(why)
        if isinstance(delay, ScaleShift):
            cfg = config.delay.scale_shift
            dmode, ss = 1, (cfg.angle_scale, cfg.angle_shift_rad, cfg.grf_scale, cfg.grf_shift_bw)
        elif isinstance(delay, NoCompensation):
            dmode, ss = 0, (0.0, 0.0, 0.0, 0.0)
        else:
            raise ValueError(f"delay compensator {type(delay).__name__} is not the fused kernel's")
        sensors = config.sensors
        vel, stride = observation._vel, observation.stride
        mcu_dt = observation._mcu_dt
        left = {"zero": 0, "mirror": 1, "fsr": 2}[sensors.left_grf]
        params = [1.0 if mcu_dt is not None else 0.0, mcu_dt or 0.0, observation._nominal_dt,
                  vel._wc, vel._wc2, vel._zw2, stride.threshold_bw, stride.default_stride_s, stride.min_stride_s,
                  float(left), float(observation.body_weight_n), 1.0 if observation._identity else 0.0,
                  float(dmode), *map(float, ss), float(stuck._bw), float(stuck.window_ns), float(stuck.load_change_bw),
                  0.0, 0.0, *self._other_frames(codec)]
        affine = [float(x) for sc in observation._affine for x in sc]
        names = KERNEL_SI_NAMES
        obs_lim = [(i, float(lo), float(hi)) for i, lo, hi, _name in obs_limits]
        # a limit on a name no sample carries is never violated (first_limit_violation skips absent names)
        si_lim = [(names.index(k), float(lo), float(hi)) for k, (lo, hi) in si_limits.items() if k in names]
        self.rx = rx
        self._k = mod.new(rx, rx._addr, rx.max_frames, observation, stuck_reason, params, affine, obs_lim, si_lim,
                          tuple(names))
        self.drain = self._k.drain
        self.drain_records = self._k.drain_records
        self.consume = self._k.consume
        self.codes = self._k.codes


def record_sender() -> Any:
    """``send_record(fds, arb, data, t)`` of the loaded kernel (`device.localbus.LocalCanBus.plain_sender`
    takes it), or None where the kernel is unavailable."""
    mod = _load()
    return None if mod is None else mod.send_record
