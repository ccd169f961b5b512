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
cache as `device.rx_kernel` (`device.cbuild`); the module carries its build identity (``BUILD_ID``:
source hash, flags, Python ABI), checked after import, so a stale or altered cache file is rebuilt or
not used. ``AFO_DEVICE_KERNEL=python``, no compiler, no headers or a failed build keep the other paths
(`unavailable_reason()`). The pure-Python path stays the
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

from device.cbuild import build_error, build_id, build_library, check_build_id
from device.rx_kernel import _CFLAGS as RX_CFLAGS
from device.rx_kernel import _SOURCE as RX_SOURCE
from device.rx_kernel import SI_NAMES, _cache_dir

__all__ = ["StepKernel", "available", "make_tail", "record_sender", "tail_committed_error", "tail_unsupported",
           "unavailable_reason"]

MODULE = "afo_step"

#: the period's tail (safety supervisor, _watch, _transmit, _emit): C source, part of `_EXT`
_TAIL = r"""
/* ------------------------------------------------------------------ the period's tail (safety, watch, transmit) */
/* Controller.step after the drain and the policy: e-stop / stop / auto-start requests, _watch, the safety
   supervisor's update, the command range check, _transmit (ACT_COMMAND every period, PC_HEARTBEAT and
   PC_CONTROL on their schedule, each encoded with its alive counter and E2E CRC and sent), _emit,
   _flush_transitions, the cycle count and last_output: tail(ctl, now_ns) -> CycleOutput, or None when this
   period is not the steady one the kernel covers (then nothing was changed, except that where it had called
   policy.artifact_changed() its answer is left as precheck_artifact() leaves it, and the Python path runs the
   period). An error that is no Exception (KeyboardInterrupt) leaves it as on the Python path. Once the commit
   began, any other error is the fault "internal error in tail: ..." and the period goes on (nothing is sent
   twice); TailCommitted only where even that could not be recorded. */

#define TX_MAXSIG 4

typedef struct {
    int id; int nsig;
    int start[TX_MAXSIG], len[TX_MAXSIG], has_f[TX_MAXSIG], has_o[TX_MAXSIG];
    double f[TX_MAXSIG], o[TX_MAXSIG]; long long lo[TX_MAXSIG], hi[TX_MAXSIG];
} tx_spec;

typedef struct {
    PyObject_HEAD
    tx_spec act, hb, ctl;
    PyObject *id_act, *id_hb, *id_ctl;            /* int keys of Controller._tx_counter */
    PyObject *st[5];                              /* State members CONFIGURED .. FAULT */
    PyObject *st_name[5];                         /* their names (_STATE_NAMES values) */
    PyObject *cycle_output;                       /* the CycleOutput type */
    PyObject *exc_send;                           /* (can.CanError, OSError, ValueError) */
    PyObject *float_zero;
    PyObject *bus, *plain;                        /* afo-local: the bus and the plain sender it made (records
                                                     written here while ctl._send_plain is that sender), or None */
    int64_t hb_period, ctl_period;
    double cmin, cmax, soft_s, max_rate;
    int64_t period_ns;
    /* interned names */
    PyObject *n_estop_req, *n_stopping, *n_safety, *n_inp, *n_state, *n_stuck, *n_samples, *n_observation, *n_si,
             *n_cable_force, *n_last_output, *n_vent, *n_off_since, *n_off_command, *n_window_ns, *n_max_force,
             *n_art_checked, *n_art_reason, *n_policy, *n_art_changed, *n_log_failure, *n_logger, *n_failure,
             *n_log_cycle, *n_mcu_state, *n_e2e, *n_bus, *n_overruns, *n_total, *n_e2e_errors, *n_bus_errors,
             *n_overrun, *n_non_finite, *n_policy_error, *n_out_of_range, *n_last_sample, *n_stale_ns,
             *n_last_status, *n_hb_ns, *n_t_start, *n_grace_ns, *n_reset_count, *n_mcu_reset, *n_last_ns,
             *n_raw_command, *n_command, *n_valve, *n_estop, *n_sample_id, *n_tx_counter, *n_raw_action,
             *n_policy_evaluated, *n_next_hb, *n_t0, *n_reset_pulse, *n_last_ctl, *n_next_ctl, *n_ev,
             *n_frames_sent, *n_send_plain, *n_msg, *n_send_bus, *n_arb, *n_data, *n_timestamp, *n_bus_obj,
             *n_closed, *n_send_fds, *n_plain_bad, *n_transitions, *n_logged_tr, *n_flush, *n_fault,
             *n_logger_failed, *n_cycle, *t_tx, *t_action;
} TailObject;

/* (GC support: the bus and the plain sender it holds could refer back to a controller that holds this kernel) */
static int Tail_traverse(TailObject *t, visitproc visit, void *arg)
{
    for (PyObject **p = &t->id_act; p <= &t->plain; ++p) Py_VISIT(*p);
    return 0;
}

static int Tail_clear(TailObject *t)
{
    for (PyObject **p = &t->id_act; p <= &t->plain; ++p) Py_CLEAR(*p);
    return 0;
}

static void Tail_dealloc(TailObject *t)
{
    PyObject_GC_UnTrack(t);
    Tail_clear(t);
    for (PyObject **p = &t->n_estop_req; p <= &t->t_action; ++p) Py_XDECREF(*p);
    Py_TYPE(t)->tp_free((PyObject *)t);
}

static uint8_t crc_table[256];
static int crc_ready = 0;
static void crc_init(void)
{
    for (int b = 0; b < 256; ++b) {
        int r = b;
        for (int i = 0; i < 8; ++i) r = (r & 0x80) ? (((r << 1) ^ 0x1D) & 0xFF) : ((r << 1) & 0xFF);
        crc_table[b] = (uint8_t)r;
    }
    crc_ready = 1;
}

/* encode payload values v (is_int: an integer argument) with counter c and sample id sid into out[8];
   0 ok, 1 a value outside its raw range (the Python encoder would raise) */
static int tx_encode(const tx_spec *s, const double *v, const int *is_int, int c, int sid, uint8_t *out)
{
    uint64_t p = 0;
    for (int q = 0; q < s->nsig; ++q) {
        long long r;
        if (is_int[q] && !s->has_f[q] && !s->has_o[q]) r = (long long)v[q];
        else {
            double x = v[q];
            if (s->has_o[q]) x = x - s->o[q];
            if (s->has_f[q]) x = x / s->f[q];
            if (!isfinite(x)) return 1;
            r = (long long)nearbyint(x);
        }
        if (r < s->lo[q] || r > s->hi[q]) return 1;
        const uint64_t m = (s->len[q] >= 64) ? ~0ULL : ((1ULL << s->len[q]) - 1);
        p |= ((uint64_t)r & m) << (s->start[q] - 24);
    }
    const unsigned w12 = (unsigned)c | ((unsigned)sid << 4);
    out[1] = w12 & 0xFF; out[2] = (w12 >> 8) & 0xFF;
    for (int j = 0; j < 5; ++j) out[3 + j] = (p >> (8 * j)) & 0xFF;
    int r = 0xFF;
    r = crc_table[r ^ (s->id & 0xFF)];
    r = crc_table[r ^ ((s->id >> 8) & 0xFF)];
    for (int j = 1; j < 8; ++j) r = crc_table[r ^ out[j]];
    out[0] = (uint8_t)(r ^ 0xFF);
    return 0;
}

/* attribute readers for the decision phase: 0 ok, 1 not the steady case (hand over), -1 error */
static int rd_none(PyObject *o, PyObject *name, int *is_none)
{
    PyObject *x = PyObject_GetAttr(o, name);
    if (x == NULL) return -1;
    *is_none = x == Py_None;
    Py_DECREF(x);
    return 0;
}

static int rd_true(PyObject *o, PyObject *name, int *out)
{
    PyObject *x = PyObject_GetAttr(o, name);
    if (x == NULL) return -1;
    *out = PyObject_IsTrue(x);
    Py_DECREF(x);
    return *out < 0 ? -1 : 0;
}

/* an exact int (or None when none_ok: *is_none = 1) */
static int rd_i64(PyObject *o, PyObject *name, int64_t *out, int *is_none)
{
    PyObject *x = PyObject_GetAttr(o, name);
    if (x == NULL) return -1;
    if (is_none != NULL) *is_none = 0;
    if (x == Py_None && is_none != NULL) { *is_none = 1; Py_DECREF(x); return 0; }
    if (!PyLong_CheckExact(x)) { Py_DECREF(x); return 1; }
    int overflow = 0;
    long long v = PyLong_AsLongLongAndOverflow(x, &overflow);
    Py_DECREF(x);
    if (overflow) return 1;
    if (v == -1 && PyErr_Occurred()) return -1;
    *out = (int64_t)v;
    return 0;
}

static int rd_f64(PyObject *o, PyObject *name, double *out)
{
    PyObject *x = PyObject_GetAttr(o, name);
    if (x == NULL) return -1;
    int r = 0;
    if (PyFloat_CheckExact(x)) *out = PyFloat_AS_DOUBLE(x);
    else r = 1;
    Py_DECREF(x);
    return r;
}

/* a number (exact float or int) as a double */
static int num_f64(PyObject *x, double *out)
{
    if (PyFloat_CheckExact(x)) { *out = PyFloat_AS_DOUBLE(x); return 0; }
    if (PyLong_CheckExact(x)) {
        int overflow = 0;
        long long v = PyLong_AsLongLongAndOverflow(x, &overflow);
        if (overflow || v > (1LL << 53) || v < -(1LL << 53)) return 1;
        *out = (double)v;
        return 0;
    }
    return 1;
}

/* the raised exception, normalised (3.11: no PyErr_GetRaisedException) */
static PyObject *fetch_exc(void)
{
    PyObject *type, *value, *tb;
    PyErr_Fetch(&type, &value, &tb);
    PyErr_NormalizeException(&type, &value, &tb);
    if (value != NULL && tb != NULL) PyException_SetTraceback(value, tb);
    Py_XDECREF(type); Py_XDECREF(tb);
    return value;
}

/* getattr(o, name, None): 0 (*out a new reference or NULL when absent), -1 another error */
static int optional_attr(PyObject *o, PyObject *name, PyObject **out)
{
    *out = PyObject_GetAttr(o, name);
    if (*out != NULL) return 0;
    if (!PyErr_ExceptionMatches(PyExc_AttributeError)) return -1;
    PyErr_Clear();
    return 0;
}

static int setattr_i64(PyObject *o, PyObject *name, int64_t v) { return setattr_steal(o, name, PyLong_FromLongLong(v)); }

#define RD(call) do { const int rc_ = (call); if (rc_) { if (rc_ < 0) goto fail; goto handover; } } while (0)

/* Controller._send for one frame (afo-local records written here, else the loop's sender); 0 sent or a bus
   error recorded as _send records it, 1 another Exception (the Python path's "internal error while sending"
   fault is then applied by the caller), -1 a failure of this code or a BaseException that is no Exception */
static int tx_send(TailObject *t, PyObject *ctl, PyObject *inp, PyObject *ev, PyObject *id, const uint8_t *d,
                   PyObject *now)
{
    PyObject *data = PyBytes_FromStringAndSize((const char *)d, 8);
    if (data == NULL) return -1;
    int sent = 0, rc = 0;
    PyObject *plain = PyObject_GetAttr(ctl, t->n_send_plain);
    if (plain == NULL) { Py_DECREF(data); return -1; }
    if (plain != Py_None && plain == t->plain) {
        PyObject *bus = Py_NewRef(t->bus);
        int closed = 0;
        PyObject *fds = NULL;
        if (rd_true(bus, t->n_closed, &closed) < 0 || (fds = PyObject_GetAttr(bus, t->n_send_fds)) == NULL) {
            Py_DECREF(bus); Py_DECREF(plain); Py_DECREF(data); return -1; }
        if (!closed && PyTuple_CheckExact(fds)) {
            /* LocalCanBus.plain_sender's send: send_record(fds, arb, data, time.time()) */
            struct timespec ts;
            clock_gettime(CLOCK_REALTIME, &ts);
            const int64_t ns = (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
            const double wall = (ns % 1000000000LL == 0) ? (double)(ns / 1000000000LL) : (double)ns / 1e9;
            PyObject *tw = PyFloat_FromDouble(wall);
            PyObject *bad = NULL;
            if (tw != NULL) {
                PyObject *a[4] = {fds, id, data, tw};
                bad = mod_send_record(NULL, a, 4);
                Py_DECREF(tw);
            }
            if (bad != NULL && bad != Py_None) {
                PyObject *r = PyObject_CallMethodOneArg(bus, t->n_plain_bad, bad);
                Py_DECREF(bad);
                bad = r;
            }
            Py_XDECREF(bad);
            sent = bad != NULL;
        } else {
            PyObject *a[2] = {id, data};
            PyObject *r = PyObject_Vectorcall(plain, a, 2, NULL);
            Py_XDECREF(r);
            sent = r != NULL;
        }
        Py_DECREF(fds); Py_DECREF(bus);
    } else if (plain != Py_None) {
        PyObject *a[2] = {id, data};
        PyObject *r = PyObject_Vectorcall(plain, a, 2, NULL);
        Py_XDECREF(r);
        sent = r != NULL;
    } else {
        PyObject *msg = PyObject_GetAttr(ctl, t->n_msg), *snd = NULL, *r = NULL;
        if (msg == NULL) { Py_DECREF(plain); Py_DECREF(data); return -1; }
        int64_t nn = PyLong_AsLongLong(now);
        if (PyObject_SetAttr(msg, t->n_arb, id) == 0 && PyObject_SetAttr(msg, t->n_data, data) == 0
            && setattr_steal(msg, t->n_timestamp, PyFloat_FromDouble((double)nn * 1e-9)) == 0
            && (snd = PyObject_GetAttr(ctl, t->n_send_bus)) != NULL) {
            r = PyObject_CallOneArg(snd, msg);
        }
        Py_XDECREF(snd); Py_XDECREF(r); Py_DECREF(msg);
        sent = r != NULL;
    }
    Py_DECREF(plain);
    if (!sent) {
        if (!PyErr_ExceptionMatches(t->exc_send)) {  /* the error stays set */
            Py_DECREF(data);
            /* not an Exception (KeyboardInterrupt, SystemExit): out of step(), as the Python path's except lets it */
            return PyErr_ExceptionMatches(PyExc_Exception) ? 1 : -1;
        }
        PyObject *exc = fetch_exc();
        PyObject *text = exc == NULL ? NULL : PyObject_Str(exc);
        Py_XDECREF(exc);
        if (text == NULL) { Py_DECREF(data); return -1; }
        int64_t n = 0;
        if (rd_i64(ctl, t->n_bus_errors, &n, NULL) != 0 || setattr_i64(ctl, t->n_bus_errors, n + 1) < 0
            || rd_i64(inp, t->n_bus_errors, &n, NULL) != 0 || setattr_i64(inp, t->n_bus_errors, n + 1) < 0) {
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_RuntimeError, "tail: bus_errors is not an int");
            Py_DECREF(text); Py_DECREF(data); return -1;
        }
        if (ev != NULL) {
            PyObject *tup = PyTuple_Pack(4, t->t_tx, id, data, text);
            if (tup == NULL || PyList_Append(ev, tup) < 0) { Py_XDECREF(tup); Py_DECREF(text); Py_DECREF(data); return -1; }
            Py_DECREF(tup);
        }
        Py_DECREF(text); Py_DECREF(data);
        return 0;
    }
    int64_t n = 0;
    rc = rd_i64(ctl, t->n_frames_sent, &n, NULL);
    if (rc != 0 || setattr_i64(ctl, t->n_frames_sent, n + 1) < 0) {
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_RuntimeError, "tail: frames_sent is not an int");
        Py_DECREF(data); return -1;
    }
    if (ev != NULL) {
        PyObject *tup = PyTuple_Pack(4, t->t_tx, id, data, Py_None);
        if (tup == NULL || PyList_Append(ev, tup) < 0) { Py_XDECREF(tup); Py_DECREF(data); return -1; }
        Py_DECREF(tup);
    }
    Py_DECREF(data);
    return 0;
}

/* Controller._next_counter */
static int next_counter(PyObject *counters, PyObject *id, int *out)
{
    PyObject *c = PyDict_GetItemWithError(counters, id);
    if (c == NULL) { if (!PyErr_Occurred()) PyErr_SetObject(PyExc_KeyError, id); return -1; }
    const long v = PyLong_AsLong(c);
    if (v == -1 && PyErr_Occurred()) return -1;
    if (v < 0 || v > 15) { PyErr_SetString(PyExc_ValueError, "tail: alive counter outside 0..15"); return -1; }
    PyObject *nv = PyLong_FromLong((v + 1) & 0xF);
    if (nv == NULL || PyDict_SetItem(counters, id, nv) < 0) { Py_XDECREF(nv); return -1; }
    Py_DECREF(nv);
    *out = (int)v;
    return 0;
}

static int64_t floordiv(int64_t a, int64_t b) { int64_t q = a / b; if ((a % b != 0) && ((a < 0) != (b < 0))) --q; return q; }

/* clock arithmetic: 1 where int64 overflows (the Python path's ints do not: the period is handed over) */
#define SUB_OV(a, b, r) __builtin_sub_overflow((int64_t)(a), (int64_t)(b), (r))
#define ADD_OV(a, b, r) __builtin_add_overflow((int64_t)(a), (int64_t)(b), (r))

/* Controller._tx_counter[id] for the encoder: an exact int 0..15 (else the Python encoder raises): 0 yes, 1 no,
   -1 error */
static int counter_ok(PyObject *counters, PyObject *id)
{
    PyObject *c = PyDict_GetItemWithError(counters, id);
    if (c == NULL) return PyErr_Occurred() ? -1 : 1;
    if (!PyLong_CheckExact(c)) return 1;
    int overflow = 0;
    const long v = PyLong_AsLongAndOverflow(c, &overflow);
    if (v == -1 && PyErr_Occurred()) return -1;
    return (overflow || v < 0 || v > 15) ? 1 : 0;
}

/* a handed-over period after policy.artifact_changed() was called: its answer for the Python path's _watch, as
   precheck_artifact() leaves it (so the file is checked once per period on either path) */
static int keep_artifact_answer(TailObject *t, PyObject *ctl, PyObject *why)
{
    if (PyObject_SetAttr(ctl, t->n_art_reason, why) < 0) return -1;
    return PyObject_SetAttr(ctl, t->n_art_checked, Py_True);
}

static PyObject *TailCommitted = NULL;  /* afo_step.TailCommitted (device.step_kernel.tail_committed_error) */

/* an error while committing (after the period's supervisor state or frames were written): an Exception becomes
   safety.fault(now, "internal error in tail: {type}: {exc}") and is cleared: 0, the commit goes on with its next
   stage (as the Python path goes on after a failed _transmit: nothing is sent twice); -1 an error that is no
   Exception (left set: out of step(), as the Python path's `except Exception` lets it), or the fault could not
   be recorded (TailCommitted raised: the loop ends the period without sending it again) */
static int tail_error(TailObject *t, PyObject *safety, PyObject *now)
{
    if (!PyErr_ExceptionMatches(PyExc_Exception)) return -1;
    PyObject *exc = fetch_exc();
    PyObject *tname = NULL, *msg = NULL, *r = NULL;
    if (exc != NULL && (tname = PyObject_GetAttrString((PyObject *)Py_TYPE(exc), "__name__")) != NULL)
        msg = PyUnicode_FromFormat("internal error in tail: %S: %S", tname, exc);
    Py_XDECREF(tname);
    if (msg != NULL) r = PyObject_CallMethodObjArgs(safety, t->n_fault, now, msg, NULL);
    Py_XDECREF(msg);
    if (r != NULL) { Py_DECREF(r); Py_XDECREF(exc); return 0; }
    PyErr_Clear();
    if (exc != NULL) PyErr_Format(TailCommitted, "%R (and its fault could not be recorded)", exc);
    else PyErr_SetString(TailCommitted, "error while committing the period (and its fault could not be recorded)");
    Py_XDECREF(exc);
    return -1;
}

static PyObject *Tail_call(TailObject *t, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "tail(ctl, now_ns: int)");
        return NULL;
    }
    PyObject *ctl = args[0], *now = args[1];
    if (!PyLong_CheckExact(now)) Py_RETURN_NONE;  /* (an int subclass, a float: the Python path's) */
    int now_ov = 0;
    const int64_t now_ns = PyLong_AsLongLongAndOverflow(now, &now_ov);
    if (now_ov) Py_RETURN_NONE;  /* outside int64: the Python path's */
    if (now_ns == -1 && PyErr_Occurred()) return NULL;
    PyObject *safety = NULL, *inp = NULL, *state = NULL, *vent = NULL, *logger = NULL, *counters = NULL;
    PyObject *result = NULL, *log_cycle = NULL, *art_why = NULL;
    PyObject *cmd = NULL, *vo = NULL, *sido = NULL, *ev = NULL;
    int b = 0, none = 0, si_state = -1, art_called = 0;
    int64_t d = 0;  /* (a clock difference) */
    /* ---- decide (nothing changed yet, but for the answer of policy.artifact_changed(): see handover) */
    RD(rd_true(ctl, t->n_estop_req, &b)); if (b) goto handover;
    RD(rd_true(ctl, t->n_stopping, &b)); if (b) goto handover;
    if ((safety = PyObject_GetAttr(ctl, t->n_safety)) == NULL) goto fail;
    if ((inp = PyObject_GetAttr(ctl, t->n_inp)) == NULL) goto fail;
    if ((state = PyObject_GetAttr(safety, t->n_state)) == NULL) goto fail;
    if (state == t->st[2]) si_state = 2; else if (state == t->st[4]) si_state = 4; else goto handover;
    /* _watch */
    RD(rd_none(ctl, t->n_stuck, &none)); if (!none) goto handover;
    RD(rd_true(ctl, t->n_samples, &b));
    int has_force = 0, vent_write = 0, vent_none = 0;
    double force = 0.0;
    if (b) {
        PyObject *obs = PyObject_GetAttr(ctl, t->n_observation);
        if (obs == NULL) goto fail;
        PyObject *si = PyObject_GetAttr(obs, t->n_si);
        Py_DECREF(obs);
        if (si == NULL) goto fail;
        if (!PyDict_CheckExact(si)) { Py_DECREF(si); goto handover; }
        PyObject *f = PyDict_GetItemWithError(si, t->n_cable_force);
        if (f == NULL && PyErr_Occurred()) { Py_DECREF(si); goto fail; }
        if (f != NULL && f != Py_None) {
            if (num_f64(f, &force)) { Py_DECREF(si); goto handover; }
            has_force = 1;
        }
        Py_DECREF(si);
    }
    if (has_force) {  /* ActuatorVentDetector.update(now, last.command, last.valve, force) */
        if ((vent = PyObject_GetAttr(ctl, t->n_vent)) == NULL) goto fail;
        PyObject *last = PyObject_GetAttr(ctl, t->n_last_output);
        if (last == NULL) goto fail;
        if (!PyTuple_Check(last) || PyTuple_GET_SIZE(last) < 2) { Py_DECREF(last); goto handover; }
        double lc = 0.0, offc = 0.0, maxf = 0.0;
        const int lv = PyObject_IsTrue(PyTuple_GET_ITEM(last, 1));
        const int bad = num_f64(PyTuple_GET_ITEM(last, 0), &lc);
        Py_DECREF(last);
        if (lv < 0) goto fail;
        if (bad) goto handover;
        PyObject *x = PyObject_GetAttr(vent, t->n_off_command);
        if (x == NULL) goto fail;
        const int bad2 = num_f64(x, &offc);
        Py_DECREF(x);
        if (bad2) goto handover;
        int64_t off_since = 0, window = 0;
        RD(rd_i64(vent, t->n_off_since, &off_since, &vent_none));
        if (lv && lc > offc) { vent_write = !vent_none; vent_none = 1; }  /* -> None */
        else if (vent_none) { vent_write = 1; vent_none = 0; }             /* -> now */
        else {
            RD(rd_i64(vent, t->n_window_ns, &window, NULL));
            if ((x = PyObject_GetAttr(vent, t->n_max_force)) == NULL) goto fail;
            const int bad3 = num_f64(x, &maxf);
            Py_DECREF(x);
            if (bad3) goto handover;
            if (SUB_OV(now_ns, off_since, &d)) goto handover;
            if (d >= window && force > maxf) goto handover;  /* not venting: the Python fault */
        }
    }
    int checked = 0;
    RD(rd_true(ctl, t->n_art_checked, &checked));
    if (checked) {
        RD(rd_none(ctl, t->n_art_reason, &none)); if (!none) goto handover;
    } else {
        PyObject *pol = PyObject_GetAttr(ctl, t->n_policy);
        if (pol == NULL) goto fail;
        PyObject *changed = NULL;
        if (optional_attr(pol, t->n_art_changed, &changed) < 0) { Py_DECREF(pol); goto fail; }
        Py_DECREF(pol);
        if (changed != NULL && changed != Py_None) {
            art_why = PyObject_CallNoArgs(changed);
            Py_DECREF(changed);
            if (art_why == NULL) goto fail;  /* the Python path calls it again and words the error */
            art_called = 1;
            if (art_why != Py_None) goto handover;
        } else {
            Py_XDECREF(changed);
        }
    }
    RD(rd_none(ctl, t->n_log_failure, &none)); if (!none) goto handover;
    if ((logger = PyObject_GetAttr(ctl, t->n_logger)) == NULL) goto fail;
    if (logger != Py_None) {
        PyObject *fl = NULL;
        if (optional_attr(logger, t->n_failure, &fl) < 0) goto fail;
        const int ok = fl == NULL || fl == Py_None;
        Py_XDECREF(fl);
        if (!ok) goto handover;
        if ((log_cycle = PyObject_GetAttr(ctl, t->n_log_cycle)) == NULL) goto fail;
        if (log_cycle == Py_None) goto handover;
    } else {  /* no logger: _emit drops what is queued; the kernel covers only an empty queue */
        PyObject *q = PyObject_GetAttr(ctl, t->n_ev);
        if (q == NULL) goto fail;
        const int empty = PyList_CheckExact(q) && PyList_GET_SIZE(q) == 0;
        Py_DECREF(q);
        if (!empty) goto handover;
    }
    /* the counters the commit adds to: exact ints (the Python path adds to anything) */
    int64_t e2e_new = 0, bus_new = 0, ign = 0;
    RD(rd_i64(inp, t->n_e2e_errors, &e2e_new, NULL));
    RD(rd_i64(inp, t->n_bus_errors, &bus_new, NULL));
    RD(rd_i64(ctl, t->n_bus_errors, &ign, NULL));
    RD(rd_i64(ctl, t->n_frames_sent, &ign, NULL));
    RD(rd_i64(ctl, t->n_cycle, &ign, NULL));
    /* SafetySupervisor.update: _detect (RUNNING), then the shaping */
    int64_t x_last = 0, x_t0 = 0, st_ns = 0, hb_ns = 0, t_start = 0, grace = 0;
    if (si_state == 2) {
        int64_t ms = 0, n = 0, last_sample = 0, last_status = 0, rc = 0, mrc = 0;
        int ms_none = 0, ls_none = 0, lst_none = 0, rc_none = 0, mrc_none = 0;
        RD(rd_i64(inp, t->n_mcu_state, &ms, &ms_none));
        if (!ms_none && ms == 4) goto handover;
        if (e2e_new != 0 || bus_new != 0) goto handover;  /* new errors: the budgets are the Python path's */
        PyObject *names[3] = {t->n_e2e, t->n_bus, t->n_overruns};
        for (int w = 0; w < 3; ++w) {
            PyObject *wc = PyObject_GetAttr(safety, names[w]);
            if (wc == NULL) goto fail;
            const int r = rd_i64(wc, t->n_total, &n, NULL);
            Py_DECREF(wc);
            RD(r);
            if (n != 0) goto handover;
        }
        RD(rd_true(inp, t->n_overrun, &b)); if (b) goto handover;
        RD(rd_none(inp, t->n_non_finite, &none)); if (!none) goto handover;
        RD(rd_none(inp, t->n_policy_error, &none)); if (!none) goto handover;
        RD(rd_none(inp, t->n_out_of_range, &none)); if (!none) goto handover;
        RD(rd_i64(inp, t->n_last_sample, &last_sample, &ls_none));
        RD(rd_i64(safety, t->n_stale_ns, &st_ns, NULL));
        if (ls_none || SUB_OV(now_ns, last_sample, &d) || d > st_ns) goto handover;
        RD(rd_i64(inp, t->n_last_status, &last_status, &lst_none));
        RD(rd_i64(safety, t->n_hb_ns, &hb_ns, NULL));
        if (lst_none || SUB_OV(now_ns, last_status, &d) || d > hb_ns) goto handover;
        RD(rd_i64(safety, t->n_t_start, &t_start, NULL));
        RD(rd_i64(safety, t->n_grace_ns, &grace, NULL));
        if (SUB_OV(now_ns, t_start, &d)) goto handover;
        if (!ms_none && ms != 2 && d > grace) goto handover;
        RD(rd_i64(safety, t->n_reset_count, &rc, &rc_none));
        RD(rd_i64(inp, t->n_mcu_reset, &mrc, &mrc_none));
        if (!rc_none && !mrc_none && rc != mrc) goto handover;
    }
    int last_none = 0;
    RD(rd_i64(safety, t->n_last_ns, &x_last, &last_none));
    int64_t dt_ns = t->period_ns;
    if (!last_none) {
        if (SUB_OV(now_ns, x_last, &d)) goto handover;
        dt_ns = d > 0 ? d : 0;
    }
    double command = 0.0;
    int valve = 0;
    if (si_state == 2) {
        double raw = 0.0, prev = 0.0;
        RD(rd_f64(inp, t->n_raw_command, &raw));
        RD(rd_f64(safety, t->n_command, &prev));
        double target = raw < t->cmin ? t->cmin : (raw > t->cmax ? t->cmax : raw);
        if (t->soft_s > 0) {
            const double ramp = (double)(now_ns - t_start) / (t->soft_s * 1e9);  /* (checked above) */
            if (ramp < 1.0) target *= (0.0 > ramp ? 0.0 : ramp);
        }
        const double step = t->max_rate * (double)dt_ns * 1e-9;
        if (target > prev + step) target = prev + step;
        else if (target < prev - step) target = prev - step;
        command = target; valve = 1;
        if (!(0.0 <= command && command <= 1.0)) goto handover;  /* the Python path's internal-error fault */
    }
    /* _transmit's frames: checked here, encoded with their counters below */
    int64_t sid = 0, next_hb = 0, next_ctl = 0, uptime_ns = 0, hb_next = 0, hb_late = 0, ctl_next = 0;
    RD(rd_i64(ctl, t->n_sample_id, &sid, NULL));
    if (sid < 0 || sid > 4095) goto handover;
    RD(rd_i64(ctl, t->n_next_hb, &next_hb, NULL));
    RD(rd_i64(ctl, t->n_t0, &x_t0, NULL));
    RD(rd_i64(ctl, t->n_next_ctl, &next_ctl, NULL));
    if (SUB_OV(now_ns, x_t0, &uptime_ns) || ADD_OV(next_hb, t->hb_period, &hb_next)
        || ADD_OV(now_ns, t->hb_period, &hb_late) || ADD_OV(now_ns, t->ctl_period, &ctl_next)) goto handover;
    int pulse = 0;
    RD(rd_true(ctl, t->n_reset_pulse, &pulse));
    if ((counters = PyObject_GetAttr(ctl, t->n_tx_counter)) == NULL) goto fail;
    if (!PyDict_CheckExact(counters)) goto handover;
    RD(counter_ok(counters, t->id_act));
    RD(counter_ok(counters, t->id_hb));
    RD(counter_ok(counters, t->id_ctl));
    const int64_t uptime_ms = floordiv(uptime_ns, 1000000) & 0xFFFF;
    {
        uint8_t probe[8];
        const double av[2] = {command, (double)valve}; const int ai[2] = {0, 1};
        if (tx_encode(&t->act, av, ai, 0, (int)sid, probe)) goto handover;
        const double hv[2] = {(double)si_state, (double)uptime_ms};
        const int hi[2] = {1, 1};
        if (tx_encode(&t->hb, hv, hi, 0, (int)sid, probe)) goto handover;
    }
    PyObject *transitions = PyObject_GetAttr(safety, t->n_transitions);
    if (transitions == NULL) goto fail;
    const Py_ssize_t ntr = PyList_Check(transitions) ? PyList_GET_SIZE(transitions) : -1;
    Py_DECREF(transitions);
    int64_t logged = 0;
    RD(rd_i64(ctl, t->n_logged_tr, &logged, NULL));
    if (ntr != logged) goto handover;
    if ((cmd = PyFloat_FromDouble(command)) == NULL || (vo = PyLong_FromLong(valve)) == NULL
        || (sido = PyLong_FromLongLong(sid)) == NULL) goto fail;
    if (logger != Py_None) {
        if ((ev = PyObject_GetAttr(ctl, t->n_ev)) == NULL) goto fail;
        if (!PyList_CheckExact(ev)) goto handover;
    }
    /* ---- commit: from here on the period is this code's; an error faults and the period goes on (tail_error) */
    int err = 0;
#define CK(call, next) do { if ((call) < 0) { if (tail_error(t, safety, now) < 0) { err = 1; goto out; } goto next; } } while (0)
    /* inp.estop = ctl._estop_request (False when read above); ctl._estop_request = False: a no-op for the False
       read above, so not written: an e-stop requested by another thread since that read (while artifact_changed's
       os.stat or a logger's failure property ran) stays set for the next period, as on the Python path, which
       clears the flag where it reads it, before those calls */
    CK(PyObject_SetAttr(inp, t->n_estop, Py_False), s_emit);
    if (e2e_new != 0) CK(setattr_i64(inp, t->n_e2e_errors, 0), s_emit);  /* (FAULT: not counted, as update) */
    if (bus_new != 0) CK(setattr_i64(inp, t->n_bus_errors, 0), s_emit);
    if (vent_write) {
        if (vent_none) CK(PyObject_SetAttr(vent, t->n_off_since, Py_None), s_emit);
        else CK(PyObject_SetAttr(vent, t->n_off_since, now), s_emit);
    }
    if (checked) CK(PyObject_SetAttr(ctl, t->n_art_checked, Py_False), s_emit);
    CK(PyObject_SetAttr(safety, t->n_last_ns, now), s_emit);
    CK(PyObject_SetAttr(safety, t->n_command, si_state == 2 ? cmd : t->float_zero), s_emit);
    CK(PyObject_SetAttr(safety, t->n_valve, vo), s_emit);
    if (si_state != 2) { Py_DECREF(cmd); cmd = Py_NewRef(t->float_zero); }
    /* _transmit */
    int sending = 1;
    {
        uint8_t d8[8];
        int c = 0;
        CK(next_counter(counters, t->id_act, &c), s_emit);
        const double av[2] = {command, (double)valve}; const int ai[2] = {0, 1};
        tx_encode(&t->act, av, ai, c, (int)sid, d8);
        const int r = tx_send(t, ctl, inp, ev, t->id_act, d8, now);
        CK(r, s_emit);
        if (r == 1) sending = 0;
    }
    if (sending && ev != NULL) {
        PyObject *raw = PyObject_GetAttr(ctl, t->n_raw_action), *pe = NULL, *tup = NULL;
        if (raw != NULL && (pe = PyObject_GetAttr(ctl, t->n_policy_evaluated)) != NULL)
            tup = PyTuple_Pack(7, t->t_action, sido, raw, cmd, vo, t->st_name[si_state], pe);
        Py_XDECREF(raw); Py_XDECREF(pe);
        const int r = tup == NULL ? -1 : PyList_Append(ev, tup);
        Py_XDECREF(tup);
        CK(r, s_emit);
    }
    if (sending && now_ns >= next_hb) {
        next_hb = hb_next <= now_ns ? hb_late : hb_next;
        CK(setattr_i64(ctl, t->n_next_hb, next_hb), s_emit);
        uint8_t d8[8];
        int c = 0;
        CK(next_counter(counters, t->id_hb, &c), s_emit);
        const double hv[2] = {(double)si_state, (double)uptime_ms};
        const int hi[2] = {1, 1};
        tx_encode(&t->hb, hv, hi, c, (int)sid, d8);
        const int r = tx_send(t, ctl, inp, ev, t->id_hb, d8, now);
        CK(r, s_emit);
        if (r == 1) sending = 0;
    }
    if (sending) {
        const int enable = si_state == 2 || si_state == 3, estop = si_state == 4;
        PyObject *key = Py_BuildValue("(iii)", enable, estop, pulse ? 1 : 0);
        CK(key == NULL ? -1 : 0, s_emit);
        PyObject *last_ctl = PyObject_GetAttr(ctl, t->n_last_ctl);
        const int ne = last_ctl == NULL ? -1 : PyObject_RichCompareBool(key, last_ctl, Py_NE);
        Py_XDECREF(last_ctl);
        if (ne < 0) Py_DECREF(key);
        CK(ne, s_emit);
        if (ne || now_ns >= next_ctl) {
            const int r0 = setattr_i64(ctl, t->n_next_ctl, ctl_next) < 0 || PyObject_SetAttr(ctl, t->n_last_ctl, key) < 0;
            Py_DECREF(key);
            CK(r0 ? -1 : 0, s_emit);
            uint8_t d8[8];
            int c = 0;
            CK(next_counter(counters, t->id_ctl, &c), s_emit);
            const double cv[3] = {(double)enable, (double)estop, (double)(pulse ? 1 : 0)};
            const int ci[3] = {1, 1, 1};
            if (tx_encode(&t->ctl, cv, ci, c, (int)sid, d8)) {
                PyErr_SetString(PyExc_RuntimeError, "PC_CONTROL values outside the DBC range");
                CK(-1, s_emit);
            }
            const int r = tx_send(t, ctl, inp, ev, t->id_ctl, d8, now);
            CK(r, s_emit);
            if (r == 1) sending = 0;
            else CK(PyObject_SetAttr(ctl, t->n_reset_pulse, Py_False), s_emit);
        } else {
            Py_DECREF(key);
        }
    }
    if (!sending) {  /* step(): safety.fault(now, f"internal error while sending: {type(exc).__name__}: {exc}") */
        PyObject *exc = fetch_exc(), *tname = NULL, *msg = NULL, *r = NULL;
        if (exc != NULL && (tname = PyObject_GetAttrString((PyObject *)Py_TYPE(exc), "__name__")) != NULL)
            msg = PyUnicode_FromFormat("internal error while sending: %S: %S", tname, exc);
        Py_XDECREF(tname);
        Py_XDECREF(exc);
        if (msg != NULL) r = PyObject_CallMethodObjArgs(safety, t->n_fault, now, msg, NULL);
        Py_XDECREF(msg);
        Py_XDECREF(r);
        CK(r == NULL ? -1 : 0, s_emit);
    }
s_emit:  /* _emit */
    if (ev != NULL && PyList_GET_SIZE(ev) > 0) {
        PyObject *fresh = PyList_New(0);
        const int r0 = fresh == NULL ? -1 : PyObject_SetAttr(ctl, t->n_ev, fresh);
        Py_XDECREF(fresh);
        CK(r0, s_flush);
        PyObject *a[2] = {now, ev};
        PyObject *r = PyObject_Vectorcall(log_cycle, a, 2, NULL);
        if (r == NULL) {
            if (!PyErr_ExceptionMatches(PyExc_Exception)) { err = 1; goto out; }
            PyObject *exc = fetch_exc();
            r = exc == NULL ? NULL : PyObject_CallMethodOneArg(ctl, t->n_logger_failed, exc);
            Py_XDECREF(exc);
        }
        Py_XDECREF(r);
        CK(r == NULL ? -1 : 0, s_flush);
    }
s_flush:  /* _flush_transitions (a send failure or an error above may have faulted) */
    {
        PyObject *tr = PyObject_GetAttr(safety, t->n_transitions);
        CK(tr == NULL ? -1 : 0, s_result);
        const Py_ssize_t n2 = PyList_Check(tr) ? PyList_GET_SIZE(tr) : 0;
        Py_DECREF(tr);
        if (n2 != ntr) {
            PyObject *r = PyObject_CallMethodNoArgs(ctl, t->n_flush);
            Py_XDECREF(r);
            CK(r == NULL ? -1 : 0, s_result);
        }
    }
s_result:  /* last_output, then the cycle count (TailCommitted before it: the loop counts the period) */
    {
        PyObject *st_now = PyObject_GetAttr(safety, t->n_state), *sid_now = NULL, *inner = NULL, *a = NULL;
        if (st_now != NULL && (sid_now = PyObject_GetAttr(ctl, t->n_sample_id)) != NULL)
            inner = PyTuple_Pack(4, cmd, vo, st_now, sid_now);
        Py_XDECREF(st_now); Py_XDECREF(sid_now);
        if (inner != NULL) a = PyTuple_Pack(1, inner);
        Py_XDECREF(inner);
        if (a != NULL) result = PyTuple_Type.tp_new((PyTypeObject *)t->cycle_output, a, NULL);
        Py_XDECREF(a);
        if (result != NULL && PyObject_SetAttr(ctl, t->n_last_output, result) < 0) Py_CLEAR(result);
        if (result == NULL) {
            if (tail_error(t, safety, now) == 0)
                PyErr_SetString(TailCommitted, "the period's CycleOutput could not be made (the fault is recorded)");
            err = 1; goto out;
        }
        int64_t cyc = 0;
        if (rd_i64(ctl, t->n_cycle, &cyc, NULL) != 0 || setattr_i64(ctl, t->n_cycle, cyc + 1) < 0) {
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_RuntimeError, "cycle is not an int");
            if (tail_error(t, safety, now) < 0) { err = 1; goto out; }  /* (else the fault is in this result) */
        }
    }
out:
#undef CK
    if (err) Py_CLEAR(result);
    goto done;
handover:
    if (art_called && keep_artifact_answer(t, ctl, art_why) < 0) goto fail;
    result = Py_NewRef(Py_None);
    goto done;
fail:
    /* an Exception while deciding: nothing was changed; the Python path meets it again and handles it */
    if (!PyErr_ExceptionMatches(PyExc_Exception)) goto done;  /* (KeyboardInterrupt ...: out of step()) */
    PyErr_Clear();
    if (art_called && keep_artifact_answer(t, ctl, art_why) < 0) PyErr_Clear();  /* (then it is called again) */
    result = Py_NewRef(Py_None);
done:
    Py_XDECREF(safety); Py_XDECREF(inp); Py_XDECREF(state); Py_XDECREF(vent); Py_XDECREF(logger);
    Py_XDECREF(counters); Py_XDECREF(log_cycle); Py_XDECREF(art_why);
    Py_XDECREF(ev); Py_XDECREF(sido); Py_XDECREF(cmd); Py_XDECREF(vo);
    return result;
}

static PyMethodDef Tail_methods[] = {
    {"tail", (PyCFunction)(void (*)(void))Tail_call, METH_FASTCALL, "the period after the policy: see device/step_kernel.py"},
    {NULL, NULL, 0, NULL}
};

static PyTypeObject TailType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "afo_step.Tail",
    .tp_basicsize = sizeof(TailObject),
    .tp_dealloc = (destructor)Tail_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_traverse = (traverseproc)Tail_traverse,
    .tp_clear = (inquiry)Tail_clear,
    .tp_free = PyObject_GC_Del,
    .tp_methods = Tail_methods,
};

static int parse_spec(PyObject *o, tx_spec *s, PyObject **id_obj)
{
    PyObject *sigs;
    if (!PyArg_ParseTuple(o, "iO", &s->id, &sigs)) return -1;
    PyObject *f = PySequence_Fast(sigs, "signals");
    if (f == NULL) return -1;
    const Py_ssize_t n = PySequence_Fast_GET_SIZE(f);
    if (n > TX_MAXSIG) { Py_DECREF(f); PyErr_SetString(PyExc_ValueError, "too many payload signals"); return -1; }
    s->nsig = (int)n;
    for (Py_ssize_t q = 0; q < n; ++q) {
        if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(f, q), "iiddLL", &s->start[q], &s->len[q], &s->f[q], &s->o[q],
                              &s->lo[q], &s->hi[q])) { Py_DECREF(f); return -1; }
        if (s->start[q] < 24 || s->len[q] < 1 || s->start[q] + s->len[q] > 64) {
            Py_DECREF(f); PyErr_SetString(PyExc_ValueError, "payload signal outside bits 24..63"); return -1; }
        s->has_f[q] = s->f[q] != 1.0; s->has_o[q] = s->o[q] != 0.0;
    }
    Py_DECREF(f);
    *id_obj = PyLong_FromLong(s->id);
    return *id_obj == NULL ? -1 : 0;
}

/* new_tail(act, hb, ctl: (id, [(start, len, factor, offset, lo, hi)]), states: 5 State members, names: their
            names, cycle_output: type, send_errors: tuple of exception types, bus, plain (or None, None),
            hb_period_ns, ctl_period_ns, command_min, command_max, soft_start_s, max_rate_per_s, period_ns) */
static PyObject *mod_new_tail(PyObject *self, PyObject *args)
{
    PyObject *act, *hb, *ctl, *states, *names, *co, *excs, *bus, *plain;
    long long hbp, ctp, per;
    double cmin, cmax, soft, rate;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOLLddddL", &act, &hb, &ctl, &states, &names, &co, &excs, &bus, &plain,
                          &hbp, &ctp, &cmin, &cmax, &soft, &rate, &per)) return NULL;
    if (!PyTuple_CheckExact(states) || PyTuple_GET_SIZE(states) != 5 || !PyTuple_CheckExact(names)
        || PyTuple_GET_SIZE(names) != 5) { PyErr_SetString(PyExc_ValueError, "states / names: 5 each"); return NULL; }
    if (!PyType_Check(co) || !PyType_IsSubtype((PyTypeObject *)co, &PyTuple_Type)) {
        PyErr_SetString(PyExc_TypeError, "cycle_output must be a tuple subclass"); return NULL; }
    if (!PyTuple_CheckExact(excs)) { PyErr_SetString(PyExc_TypeError, "send_errors: a tuple"); return NULL; }
    if (hbp <= 0 || ctp <= 0 || per <= 0) { PyErr_SetString(PyExc_ValueError, "periods must be > 0"); return NULL; }
    if (!crc_ready) crc_init();
    TailObject *t = PyObject_GC_New(TailObject, &TailType);
    if (t == NULL) return NULL;
    char *base = (char *)&t->act;
    memset(base, 0, sizeof(TailObject) - offsetof(TailObject, act));
    PyObject_GC_Track(t);
    if (parse_spec(act, &t->act, &t->id_act) < 0 || parse_spec(hb, &t->hb, &t->id_hb) < 0
        || parse_spec(ctl, &t->ctl, &t->id_ctl) < 0) { Py_DECREF(t); return NULL; }
    if (t->act.nsig != 2 || t->hb.nsig != 2 || t->ctl.nsig != 3) {
        Py_DECREF(t); PyErr_SetString(PyExc_ValueError, "ACT_COMMAND 2, PC_HEARTBEAT 2, PC_CONTROL 3 signals"); return NULL; }
    for (int i = 0; i < 5; ++i) {
        t->st[i] = Py_NewRef(PyTuple_GET_ITEM(states, i));
        t->st_name[i] = Py_NewRef(PyTuple_GET_ITEM(names, i));
    }
    t->cycle_output = Py_NewRef(co);
    t->exc_send = Py_NewRef(excs);
    t->bus = Py_NewRef(bus);
    t->plain = Py_NewRef(plain);
    if ((t->float_zero = PyFloat_FromDouble(0.0)) == NULL) { Py_DECREF(t); return NULL; }
    t->hb_period = hbp; t->ctl_period = ctp; t->period_ns = per;
    t->cmin = cmin; t->cmax = cmax; t->soft_s = soft; t->max_rate = rate;
#define INTERN(field, text) if ((t->field = PyUnicode_InternFromString(text)) == NULL) { Py_DECREF(t); return NULL; }
    INTERN(n_estop_req, "_estop_request") INTERN(n_stopping, "_stopping") INTERN(n_safety, "safety")
    INTERN(n_inp, "_inp") INTERN(n_state, "state") INTERN(n_stuck, "_stuck_reason") INTERN(n_samples, "samples")
    INTERN(n_observation, "observation") INTERN(n_si, "si") INTERN(n_cable_force, "cable_force")
    INTERN(n_last_output, "last_output") INTERN(n_vent, "_vent_check") INTERN(n_off_since, "_off_since")
    INTERN(n_off_command, "off_command") INTERN(n_window_ns, "window_ns") INTERN(n_max_force, "max_vented_force_n")
    INTERN(n_art_checked, "_artifact_checked") INTERN(n_art_reason, "_artifact_reason") INTERN(n_policy, "policy")
    INTERN(n_art_changed, "artifact_changed") INTERN(n_log_failure, "_log_failure") INTERN(n_logger, "_logger")
    INTERN(n_failure, "failure") INTERN(n_log_cycle, "_log_cycle") INTERN(n_mcu_state, "mcu_state")
    INTERN(n_e2e, "_e2e") INTERN(n_bus, "_bus") INTERN(n_overruns, "_overruns") INTERN(n_total, "_total")
    INTERN(n_e2e_errors, "e2e_errors") INTERN(n_bus_errors, "bus_errors") INTERN(n_overrun, "overrun")
    INTERN(n_non_finite, "non_finite") INTERN(n_policy_error, "policy_error") INTERN(n_out_of_range, "out_of_range")
    INTERN(n_last_sample, "last_sample_ns") INTERN(n_stale_ns, "_stale_ns") INTERN(n_last_status, "last_mcu_status_ns")
    INTERN(n_hb_ns, "_heartbeat_ns") INTERN(n_t_start, "_t_start") INTERN(n_grace_ns, "_grace_ns")
    INTERN(n_reset_count, "_reset_count") INTERN(n_mcu_reset, "mcu_reset_count") INTERN(n_last_ns, "_last_ns")
    INTERN(n_raw_command, "raw_command") INTERN(n_command, "command") INTERN(n_valve, "valve")
    INTERN(n_estop, "estop") INTERN(n_sample_id, "sample_id") INTERN(n_tx_counter, "_tx_counter")
    INTERN(n_raw_action, "raw_action") INTERN(n_policy_evaluated, "policy_evaluated") INTERN(n_next_hb, "_next_hb")
    INTERN(n_t0, "_t0") INTERN(n_reset_pulse, "_reset_pulse") INTERN(n_last_ctl, "_last_ctl")
    INTERN(n_next_ctl, "_next_ctl") INTERN(n_ev, "_ev") INTERN(n_frames_sent, "frames_sent")
    INTERN(n_send_plain, "_send_plain") INTERN(n_msg, "_msg") INTERN(n_send_bus, "_send_bus")
    INTERN(n_arb, "arbitration_id") INTERN(n_data, "data") INTERN(n_timestamp, "timestamp") INTERN(n_bus_obj, "bus")
    INTERN(n_closed, "_closed") INTERN(n_send_fds, "_send_fds") INTERN(n_plain_bad, "_plain_failed")
    INTERN(n_transitions, "transitions") INTERN(n_logged_tr, "_logged_transitions") INTERN(n_flush, "_flush_transitions")
    INTERN(n_fault, "fault") INTERN(n_logger_failed, "_logger_failed") INTERN(n_cycle, "cycle")
    INTERN(t_tx, "/can/tx") INTERN(t_action, "/action")
#undef INTERN
    return (PyObject *)t;
}
"""

_EXT = r"""
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stddef.h>
#include <errno.h>
#include <sys/socket.h>
#include <time.h>
#include <math.h>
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
    /* per-frame payload / id objects of one drain (max_frames each: up to 2 x 512 KiB, so on the heap,
       allocated once; NULL between calls) */
    PyObject **datas, **arbs;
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
    PyMem_Free(k->mt); PyMem_Free(k->mv); PyMem_Free(k->datas); PyMem_Free(k->arbs);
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
    PyObject **datas = k->datas, **arbs = k->arbs;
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
    for (Py_ssize_t i = 0; i < got; ++i) { Py_CLEAR(datas[i]); Py_CLEAR(arbs[i]); }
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
    PyObject **datas = k->datas, **arbs = k->arbs;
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
    for (Py_ssize_t i = 0; i < got; ++i) { Py_CLEAR(datas[i]); Py_CLEAR(arbs[i]); }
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
    k->datas = PyMem_Calloc(max_frames, sizeof(PyObject *));
    k->arbs = PyMem_Calloc(max_frames, sizeof(PyObject *));
    if (!k->ids || !k->data || !k->codes || !k->samples || !k->mt || !k->mv || !k->datas || !k->arbs) {
        Py_DECREF(k); return PyErr_NoMemory(); }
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

""" + _TAIL + r"""
static PyMethodDef mod_methods[] = {
    {"new", mod_new, METH_VARARGS, "a Step kernel (see device/step_kernel.py)"},
    {"new_tail", mod_new_tail, METH_VARARGS, "a Tail kernel (see device/step_kernel.py)"},
    {"state_size", mod_state_size, METH_NOARGS, "sizeof(rx_state)"},
    {"send_record", (PyCFunction)(void (*)(void))mod_send_record, METH_FASTCALL, "one afo-local record to fds"},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "afo_step", NULL, -1, mod_methods};

const char *afo_build_id(void);  /* appended by device.cbuild: this build's source / flags / ABI identity */

PyMODINIT_FUNC PyInit_afo_step(void)
{
    if (PyType_Ready(&StepType) < 0 || PyType_Ready(&TailType) < 0) return NULL;
    PyObject *m = PyModule_Create(&moddef);
    if (m != NULL && PyModule_AddStringConstant(m, "BUILD_ID", afo_build_id()) < 0) { Py_DECREF(m); return NULL; }
    if (m != NULL && TailCommitted == NULL) {
        TailCommitted = PyErr_NewException("afo_step.TailCommitted", PyExc_RuntimeError, NULL);
        if (TailCommitted == NULL) { Py_DECREF(m); return NULL; }
    }
    if (m != NULL && PyModule_AddObject(m, "TailCommitted", Py_NewRef(TailCommitted)) < 0) {
        Py_DECREF(TailCommitted); Py_DECREF(m); return NULL; }
    return m;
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

        cflags = (*RX_CFLAGS, f"-I{include}")
        path = build_library(MODULE, _EXT, cflags, _cache_dir())
        loader = importlib.machinery.ExtensionFileLoader(MODULE, str(path))
        spec = importlib.util.spec_from_file_location(MODULE, str(path), loader=loader)
        mod = importlib.util.module_from_spec(spec)
        loader.exec_module(mod)
        # not trusted by file name alone: the module must carry the identity of this source, these flags
        # and this interpreter's ABI (`device.cbuild`); a stale or altered file keeps the other paths
        check_build_id(getattr(mod, "BUILD_ID", None), build_id(_EXT, cflags), path)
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


#: the command frames the tail encodes, in the loop's payload order (one definition: `device.loop`)
from device.loop import COMMAND_PAYLOADS as TAIL_FRAMES  # noqa: E402  (device.loop imports this module lazily)


def tail_unsupported(config, codec, encoders) -> Optional[str]:
    """Why the period's tail cannot run in C for this controller (None when it can): the loop's command-frame
    encoders must be the codec's positional ones (DBC payload order as the loop passes the values), and the
    command limits floats (the Python supervisor returns them as they are)."""
    if _load() is None:
        return f"fused step kernel unavailable: {_ERROR}"
    for (name, order), enc in zip(TAIL_FRAMES, encoders):
        if not hasattr(codec, "encoder_args") or enc is not codec.encoder_args(name):
            return f"{name}: the loop's encoder is not the codec's positional one (payload order {order})"
    sc = config.safety
    for key in ("command_min", "command_max"):
        if type(getattr(sc, key)) is not float:
            return f"safety.{key} is not a float"
    return None


def _tx_spec(codec, name: str) -> tuple:
    from device.protocol.layout import PAYLOAD_START

    sigs = [(s.start, s.length, float(s.factor), float(s.offset), *map(int, s.encode_limits))
            for s in codec.frame(name).signals if s.start >= PAYLOAD_START]
    return (codec.frame_id(name), sigs)


def make_tail(codec, safety_cfg, period_ns: int, hb_period_ns: int, ctl_period_ns: int, states: tuple,
              state_names: tuple, cycle_output: type, send_errors: tuple, bus, plain) -> Any:
    """The compiled tail of a period, ``tail(ctl, now_ns) -> CycleOutput | None`` (see `_TAIL` and
    `device.loop.Controller.step`): `bus` / `plain` the afo-local bus and its `plain_sender` (records written
    by the kernel), or None / None (the loop's own sender is called)."""
    mod = _load()
    if mod is None:
        raise RuntimeError(f"fused step kernel unavailable: {_ERROR}")
    sc = safety_cfg
    return mod.new_tail(*(_tx_spec(codec, name) for name, _ in TAIL_FRAMES), states, state_names, cycle_output,
                        send_errors, bus, plain, int(hb_period_ns), int(ctl_period_ns), float(sc.command_min),
                        float(sc.command_max), float(sc.soft_start_s), float(sc.max_rate_per_s),
                        int(period_ns)).tail


def tail_committed_error() -> type:
    """``TailCommitted``: what the compiled tail raises when it began a period (state written, frames possibly
    sent) and could not even record its fault; the loop then ends the period without sending it again
    (`device.loop.Controller._tail_failed`). Any other error after the commit began is the fault ``internal
    error in tail: ...`` and the period goes on, in C."""
    mod = _load()
    if mod is None:
        raise RuntimeError(f"fused step kernel unavailable: {_ERROR}")
    return mod.TailCommitted


def record_sender() -> Any:
    """``send_record(fds, arb, data, t)`` of the loaded kernel (`device.localbus.LocalCanBus.plain_sender`
    takes it), or None where the kernel is unavailable."""
    mod = _load()
    return None if mod is None else mod.send_record
