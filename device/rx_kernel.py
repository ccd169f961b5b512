"""Optional compiled receive path of the control loop: one C call per drain.

For every frame the loop drained in one period, the kernel does what the pure-Python path of
`device.loop.Controller._drain` does with `device.protocol` (decode from the DBC layout tables, E2E
CRC check), `device.protocol.CounterChecker` (alive counter: ok / repeated / jumped n),
`device.observation.SampleAssembler` (sample-id assembly, stale frames, dropped partial samples) and
`device.observation.make_si_converter` (DBC scale/offset, then the sensor models to SI: encoder ->
rad, load cell -> N, F/T bias, FSR conductance law), writing per-frame result codes and the SI values
of each completed sample into preallocated buffers. Python keeps everything else (the observation,
delay compensation, safety, logging), and the frames the kernel does not take (error frames, 29-bit
ids, ids outside the contract, payloads that are not 8 bytes) go through the Python reference code
unchanged. The pure-Python path stays the reference: tests compare the two on random and corrupted
frames (same SI values bit for bit, same E2E decisions, same assembled samples).

Built once with the system C compiler (``cc``, as `hil_sim.plant_kernel` does; ctypes, no Python
headers) into ``$AFO_DEVICE_KERNEL_CACHE`` or ``~/.cache/afo-controller/device``, keyed by the hash
of the source, flags and interpreter ABI; the loaded library must report that identity
(`device.cbuild.build_id`), so a stale or altered cache file is rebuilt or not used.
``AFO_DEVICE_KERNEL=python``, a missing compiler or a failed build keep the Python path
(`unavailable_reason()` says why).

Result code of frame i (``codes[i]``), bit fields:
  bits 0-3  kind: 0 sensor frame taken, 1 other contract frame (CRC and counter checked; Python
            decodes its signals), 2 bad CRC (dropped), 3 not handled here (Python reference path)
  bits 4-5  counter verdict: 0 ok, 1 repeated (frame dropped after the check), 2 jumped
  bits 8-11 frames lost (jumped)
  bits 16+  1 + index of the sample this frame completed (0: none)
"""

from __future__ import annotations

import ctypes
import os
import struct
import subprocess
from pathlib import Path
from typing import Optional

from device.cbuild import BUILD_ID_SYMBOL, build_error, build_id, build_library, cache_dir, check_build_id
from device.protocol.layout import HEADER_NAMES

__all__ = [
    "KIND_CRC",
    "KIND_OTHER",
    "KIND_PYTHON",
    "KIND_SENSOR",
    "SI_NAMES",
    "RxKernel",
    "available",
    "si_names",
    "unavailable_reason",
]

KIND_SENSOR, KIND_OTHER, KIND_CRC, KIND_PYTHON = 0, 1, 2, 3
V_OK, V_REPEATED, V_JUMPED = 0, 1, 2
#: SI values of a completed sample, in `make_si_converter`'s order (absent optional frames left out)
SI_NAMES = ("orthosis_angle", "cable_force", "cuff_fx", "cuff_fy", "cuff_mz", "grf_r_heel", "grf_r_fore",
            "grf_r_total", "grf_l_heel", "grf_l_fore", "grf_l_total")
SAMPLE_STRIDE = 16  # doubles per completed sample: id, mask, <= 11 SI values, frame index at 14, count at 15
ROLES = ("ENCODER", "LOADCELL", "FT_CUFF", "FSR_RIGHT", "FSR_LEFT")
ROLE_SIGNALS = {"ENCODER": ("EncCount",), "LOADCELL": ("LcCode",), "FT_CUFF": ("FxCode", "FyCode", "MzCode"),
                "FSR_RIGHT": ("HeelCode", "ForeCode"), "FSR_LEFT": ("HeelCode", "ForeCode")}
MAX_SIGNALS = 8
MAX_PENDING = 8

_SOURCE = r"""
#include <stdint.h>
#include <string.h>
#include <math.h>

#define MAXSIG 8
#define MAXFR 16
#define MAXPEND 8
#define NROLE 5

typedef struct {
    int32_t id, role;                  /* role 0..4 = ENCODER..FSR_LEFT, -1 other contract frame */
    int32_t nsig;
    int32_t start[MAXSIG], len[MAXSIG], sgn[MAXSIG], has_f[MAXSIG], has_o[MAXSIG];
    double f[MAXSIG], o[MAXSIG];
} frame_spec;

typedef struct {
    int32_t sid, count, mask, order;
    double v[NROLE][MAXSIG];
} pending_t;

typedef struct {
    /* configuration (set once from Python) */
    int32_t nframes;
    frame_spec fr[MAXFR];
    int16_t slot_of_id[2048];          /* 11-bit id -> index into fr, -1 not in the contract */
    int32_t required_mask, n_required;
    int32_t sig_idx[NROLE][3];         /* payload index of each signal the SI laws read */
    double enc_scale, enc_sign, enc_zero, lc_dbc, lc_npc, bx, by, bm, fh;
    int32_t lc_zero, zh, zf, fsr_full;
    uint8_t crc_table[256];
    /* state */
    int32_t last_counter[MAXFR];       /* -1: none seen */
    int32_t cnt_ok[MAXFR], cnt_rep[MAXFR], cnt_jump[MAXFR], cnt_lost[MAXFR];
    int32_t last_sid;                  /* -1: none completed */
    int32_t npend, order_seq;
    pending_t pend[MAXPEND];
    int64_t completed, dropped_partial, stale_frames;
} rx_state;

static double fsr_law(double code, int32_t zero, double fh, int32_t full)
{
    double c = code - (double)zero;
    const double top = (double)(full - 1);
    if (c < 0) c = 0.0; else if (c > top) c = top;
    return fh * c / ((double)full - c);
}

static void remove_pending(rx_state *s, int k)
{
    s->pend[k] = s->pend[s->npend - 1];
    s->npend -= 1;
}

static int oldest_pending(const rx_state *s)
{
    int best = 0;
    for (int k = 1; k < s->npend; ++k) if (s->pend[k].order < s->pend[best].order) best = k;
    return best;
}

/* SI of a completed entry into out[0..15]: sample id, mask, then the present SI values in SI_NAMES
   order (absent optional frames left out), out[15] = how many */
static void to_si(const rx_state *s, const pending_t *e, double *out)
{
    const double *enc = e->v[0], *lc = e->v[1], *ft = e->v[2], *r = e->v[3], *l = e->v[4];
    int m = 2;
    out[0] = (double)e->sid;
    out[1] = (double)e->mask;
    out[m++] = s->enc_sign * (enc[s->sig_idx[0][0]] * s->enc_scale - s->enc_zero);
    if (e->mask & 2)
        out[m++] = ((double)(int64_t)nearbyint(lc[s->sig_idx[1][0]] / s->lc_dbc) - (double)s->lc_zero) * s->lc_npc;
    if (e->mask & 4) {
        out[m++] = ft[s->sig_idx[2][0]] - s->bx;
        out[m++] = ft[s->sig_idx[2][1]] - s->by;
        out[m++] = ft[s->sig_idx[2][2]] - s->bm;
    }
    const double heel = fsr_law(r[s->sig_idx[3][0]], s->zh, s->fh, s->fsr_full);
    const double fore = fsr_law(r[s->sig_idx[3][1]], s->zf, s->fh, s->fsr_full);
    out[m++] = heel; out[m++] = fore; out[m++] = heel + fore;
    if (e->mask & 16) {
        const double lh = fsr_law(l[s->sig_idx[4][0]], s->zh, s->fh, s->fsr_full);
        const double lf = fsr_law(l[s->sig_idx[4][1]], s->zf, s->fh, s->fsr_full);
        out[m++] = lh; out[m++] = lf; out[m++] = lh + lf;
    }
    out[15] = (double)(m - 2);
}

void rx_reset(rx_state *s, int counters, int assembler)
{
    if (counters) for (int i = 0; i < MAXFR; ++i) s->last_counter[i] = -1;
    if (assembler) { s->npend = 0; s->last_sid = -1; }
}

/* n frames: ids[i] (0xFFFF = not for the kernel), data[8 i .. 8 i + 7]. Returns the number of
   completed samples (written to samples[16 k ..]) + 256 x the number of frames whose code, sample
   index aside, is not 0 ("sensor frame taken, counter ok"); codes[i] as documented in device/rx_kernel.py. */
int rx_batch(rx_state *s, int n, const uint16_t *ids, const uint8_t *data, int32_t *codes, double *samples)
{
    int nsamp = 0, special = 0;
    for (int i = 0; i < n; ++i) {
        const unsigned id = ids[i];
        const int slot = id < 2048 ? s->slot_of_id[id] : -1;
        if (slot < 0) { codes[i] = 3; continue; }
        const uint8_t *d = data + 8 * i;
        /* E2E CRC-8/SAE-J1850 over id lo, id hi, bytes 1..7 */
        unsigned r = 0xFF;
        r = s->crc_table[r ^ (id & 0xFF)];
        r = s->crc_table[r ^ ((id >> 8) & 0xFF)];
        for (int j = 1; j < 8; ++j) r = s->crc_table[r ^ d[j]];
        if (((r ^ 0xFF) & 0xFF) != d[0]) { codes[i] = 2; continue; }
        const unsigned w12 = (unsigned)d[1] | ((unsigned)d[2] << 8);
        const int counter = (int)(w12 & 15), sid = (int)(w12 >> 4);
        /* alive counter (device.protocol.CounterChecker.check) */
        int verdict = 0, lost = 0;
        const int prev = s->last_counter[slot];
        if (prev < 0 || counter == ((prev + 1) & 15)) {
            s->last_counter[slot] = counter;
            s->cnt_ok[slot] += 1;
        } else if (counter == prev) {
            s->cnt_rep[slot] += 1;
            verdict = 1;
        } else {
            s->last_counter[slot] = counter;
            lost = (counter - prev - 1) & 15;
            s->cnt_jump[slot] += 1;
            s->cnt_lost[slot] += lost;
            verdict = 2;
        }
        const frame_spec *fs = &s->fr[slot];
        int code = (verdict << 4) | (lost << 8);
        if (fs->role < 0) { codes[i] = code | 1; continue; }
        if (verdict == 1) { codes[i] = code; continue; }
        /* sample assembly (device.observation.SampleAssembler.add) */
        const int last = s->last_sid;
        if (last >= 0 && ((last - sid) & 4095) < 2048) { s->stale_frames += 1; codes[i] = code; continue; }
        int k = -1;
        for (int q = 0; q < s->npend; ++q) if (s->pend[q].sid == sid) { k = q; break; }
        if (k < 0) {
            if (s->npend >= MAXPEND) { remove_pending(s, oldest_pending(s)); s->dropped_partial += 1; }
            k = s->npend++;
            s->pend[k].sid = sid; s->pend[k].count = 0; s->pend[k].mask = 0; s->pend[k].order = s->order_seq++;
        }
        pending_t *e = &s->pend[k];
        const int bit = 1 << fs->role;
        if (!(e->mask & bit) && (s->required_mask & bit)) e->count += 1;
        e->mask |= bit;
        /* decode the payload from the layout table (little-endian bit numbering, DBC scale/offset) */
        uint64_t w = 0;
        for (int j = 7; j >= 0; --j) w = (w << 8) | d[j];
        for (int q = 0; q < fs->nsig; ++q) {
            const int ln = fs->len[q];
            uint64_t raw = (w >> fs->start[q]) & ((ln >= 64) ? ~0ULL : ((1ULL << ln) - 1));
            int64_t v = (int64_t)raw;
            if (fs->sgn[q] && (raw >> (ln - 1)) & 1) v -= (int64_t)1 << ln;
            double x = (double)v;
            if (fs->has_f[q]) x = x * fs->f[q];
            if (fs->has_o[q]) x = x + fs->o[q];
            e->v[fs->role][q] = x;
        }
        if (e->count < s->n_required) { codes[i] = code; continue; }
        pending_t done = *e;
        remove_pending(s, k);
        for (int q = 0; q < s->npend;) {
            const int dd = (sid - s->pend[q].sid) & 4095;
            if (dd > 0 && dd < 2048) { remove_pending(s, q); s->dropped_partial += 1; } else ++q;
        }
        s->last_sid = sid;
        s->completed += 1;
        to_si(s, &done, samples + 16 * nsamp);
        samples[16 * nsamp + 14] = (double)i;  /* the frame that completed it */
        nsamp += 1;
        codes[i] = code | (nsamp << 16);
    }
    for (int i = 0; i < n; ++i) special += (codes[i] & 0xFFFF) != 0;
    return nsamp + 256 * special;
}

void rx_init_crc(rx_state *s)
{
    for (int b = 0; b < 256; ++b) {
        unsigned r = (unsigned)b;
        for (int j = 0; j < 8; ++j) r = (r & 0x80) ? (((r << 1) ^ 0x1D) & 0xFF) : ((r << 1) & 0xFF);
        s->crc_table[b] = (uint8_t)r;
    }
}

int rx_state_size(void) { return (int)sizeof(rx_state); }
"""

#: -ffp-contract=off: no fused multiply-add, so every operation rounds as the Python code it mirrors
_CFLAGS: tuple[str, ...] = ("-O2", "-ffp-contract=off")


class _FrameSpec(ctypes.Structure):
    _fields_ = [("id", ctypes.c_int32), ("role", ctypes.c_int32), ("nsig", ctypes.c_int32)] + [
        (n, ctypes.c_int32 * MAX_SIGNALS) for n in ("start", "len", "sgn", "has_f", "has_o")
    ] + [("f", ctypes.c_double * MAX_SIGNALS), ("o", ctypes.c_double * MAX_SIGNALS)]


class _Pending(ctypes.Structure):
    _fields_ = [("sid", ctypes.c_int32), ("count", ctypes.c_int32), ("mask", ctypes.c_int32),
                ("order", ctypes.c_int32), ("v", (ctypes.c_double * MAX_SIGNALS) * 5)]


class _State(ctypes.Structure):
    _fields_ = [
        ("nframes", ctypes.c_int32),
        ("fr", _FrameSpec * 16),
        ("slot_of_id", ctypes.c_int16 * 2048),
        ("required_mask", ctypes.c_int32),
        ("n_required", ctypes.c_int32),
        ("sig_idx", (ctypes.c_int32 * 3) * 5),
        ("enc_scale", ctypes.c_double), ("enc_sign", ctypes.c_double), ("enc_zero", ctypes.c_double),
        ("lc_dbc", ctypes.c_double), ("lc_npc", ctypes.c_double),
        ("bx", ctypes.c_double), ("by", ctypes.c_double), ("bm", ctypes.c_double), ("fh", ctypes.c_double),
        ("lc_zero", ctypes.c_int32), ("zh", ctypes.c_int32), ("zf", ctypes.c_int32), ("fsr_full", ctypes.c_int32),
        ("crc_table", ctypes.c_uint8 * 256),
        ("last_counter", ctypes.c_int32 * 16),
        ("cnt_ok", ctypes.c_int32 * 16), ("cnt_rep", ctypes.c_int32 * 16),
        ("cnt_jump", ctypes.c_int32 * 16), ("cnt_lost", ctypes.c_int32 * 16),
        ("last_sid", ctypes.c_int32),
        ("npend", ctypes.c_int32), ("order_seq", ctypes.c_int32),
        ("pend", _Pending * MAX_PENDING),
        ("completed", ctypes.c_int64), ("dropped_partial", ctypes.c_int64), ("stale_frames", ctypes.c_int64),
    ]




def si_names(mask: int) -> tuple[str, ...]:
    """The `SI_NAMES` a completed sample with present-frame `mask` carries, in order."""
    out = ["orthosis_angle"]
    if mask & 2:
        out.append("cable_force")
    if mask & 4:
        out += ["cuff_fx", "cuff_fy", "cuff_mz"]
    out += ["grf_r_heel", "grf_r_fore", "grf_r_total"]
    if mask & 16:
        out += ["grf_l_heel", "grf_l_fore", "grf_l_total"]
    return tuple(out)


_LIB: Optional[ctypes.CDLL] = None
_ERROR: Optional[str] = None


def _cache_dir() -> Path:
    return cache_dir("AFO_DEVICE_KERNEL_CACHE", "device")


def _load() -> Optional[ctypes.CDLL]:
    global _LIB, _ERROR
    if _LIB is not None or _ERROR is not None:
        return _LIB
    if os.environ.get("AFO_DEVICE_KERNEL", "auto").lower() == "python":
        _ERROR = "disabled by AFO_DEVICE_KERNEL=python"
        return None
    try:
        lib_path = build_library("rx_kernel", _SOURCE, _CFLAGS, _cache_dir())
        # PyDLL: the calls keep the GIL (a CDLL call releases and re-takes it: ~3 us, and the MCAP writer
        # thread may take it meanwhile and hold it for up to the switch interval)
        lib = ctypes.PyDLL(str(lib_path))
        # the file name is not trusted alone: the library must report the identity of this source, these
        # flags and this interpreter (`device.cbuild`); a stale or altered file keeps the Python path
        ident = getattr(lib, BUILD_ID_SYMBOL, None)
        if ident is not None:
            ident.restype, ident.argtypes = ctypes.c_char_p, []
        check_build_id(None if ident is None else ident(), build_id(_SOURCE, _CFLAGS), lib_path)
        lib.rx_state_size.restype = ctypes.c_int
        lib.rx_state_size.argtypes = []
        if lib.rx_state_size() != ctypes.sizeof(_State):
            raise RuntimeError(f"rx_state layout mismatch ({lib.rx_state_size()} vs {ctypes.sizeof(_State)} bytes)")
        # rx_batch(state*, int n, const uint16_t *ids, const uint8_t *data, int32_t *codes, double *samples):
        # no argtypes, called with ready c_void_p objects, an int and two bytes (ctypes' default
        # conversions; ~25 % less call overhead than converting through argtypes, measured cold)
        lib.rx_batch.restype = ctypes.c_int
        lib.rx_reset.restype = None
        lib.rx_reset.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int]
        lib.rx_init_crc.restype = None
        lib.rx_init_crc.argtypes = [ctypes.c_void_p]
        _LIB = lib
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        _ERROR = build_error(exc)
    return _LIB


def available() -> bool:
    """Whether the compiled receive kernel is built and loaded here."""
    return _load() is not None


def unavailable_reason() -> Optional[str]:
    """Why the kernel is not used (None when it is)."""
    _load()
    return _ERROR


class RxKernel:
    """The kernel bound to one contract, sensor model and set of required frames.

    ``run(n, ids_bytes, data_bytes) -> completed + 256 * special``: `ids_bytes` is ``n`` little-endian
    uint16 ids (0xFFFF: leave the frame to Python), `data_bytes` the ``8 n`` payload bytes; afterwards
    ``codes[i]`` is frame i's result code and ``samples[16 k : 16 k + 16]`` completed sample k: sample
    id, present-frame mask (bit i = `ROLES[i]`), the present `SI_NAMES` values in order (absent
    optional frames left out), at index 14 the index of the frame that completed it and at index 15
    how many values there are. `special` counts frames whose code, the completed-sample index aside,
    is not 0 (sensor frame taken, counter ok).
    """

    def __init__(self, codec, model, required: tuple[str, ...], max_frames: int) -> None:
        from device.sensors import DBC_ENCODER_COUNTS_PER_REV, DBC_LOADCELL_N_PER_CODE, FSR_FULL_SCALE

        lib = _load()
        if lib is None:
            raise RuntimeError(f"device receive kernel unavailable: {_ERROR}")
        for need in ("ENCODER", "FSR_RIGHT"):
            if need not in required:
                raise ValueError(f"the receive kernel needs {need} among the required frames")
        self._lib = lib
        st = self._state = _State()
        lib.rx_init_crc(ctypes.byref(st))
        frames = codec.frames
        if len(frames) > 16:
            raise ValueError(f"the receive kernel takes at most 16 frames, the contract has {len(frames)}")
        for i in range(2048):
            st.slot_of_id[i] = -1
        for k, spec in enumerate(frames):
            if not 0 <= spec.frame_id < 2048:
                raise ValueError(f"frame {spec.name}: id {spec.frame_id:#x} is not an 11-bit id")
            fs = st.fr[k]
            fs.id = spec.frame_id
            fs.role = ROLES.index(spec.name) if spec.name in ROLES else -1
            payload = [s for s in spec.signals if s.name not in HEADER_NAMES]
            if len(payload) > MAX_SIGNALS:
                raise ValueError(f"frame {spec.name}: more than {MAX_SIGNALS} signals")
            fs.nsig = len(payload)
            for q, s in enumerate(payload):
                if s.start + s.length > 64:
                    raise ValueError(f"{spec.name}.{s.name}: beyond the 8-byte frame")
                fs.start[q], fs.len[q], fs.sgn[q] = s.start, s.length, int(bool(s.signed))
                fs.has_f[q], fs.f[q] = int(s.factor != 1), float(s.factor)
                fs.has_o[q], fs.o[q] = int(s.offset != 0), float(s.offset)
            if fs.role >= 0:
                names = [s.name for s in payload]
                for j, sig in enumerate(ROLE_SIGNALS[spec.name]):
                    st.sig_idx[fs.role][j] = names.index(sig)
            st.slot_of_id[spec.frame_id] = k
        st.nframes = len(frames)
        mask = 0
        for name in set(required):
            mask |= 1 << ROLES.index(name)
        st.required_mask, st.n_required = mask, len(set(required))
        st.enc_scale = DBC_ENCODER_COUNTS_PER_REV / model.encoder_counts_per_rev
        st.enc_sign, st.enc_zero = float(model.encoder_sign), float(model.encoder_zero_rad)
        st.lc_dbc, st.lc_npc = float(DBC_LOADCELL_N_PER_CODE), float(model.loadcell_n_per_code)
        st.lc_zero = int(model.loadcell_zero_code)
        st.bx, st.by, st.bm = float(model.ft_bias_fx_n), float(model.ft_bias_fy_n), float(model.ft_bias_mz_nm)
        st.fh = float(model.fsr_f_half_n)
        st.zh, st.zf, st.fsr_full = int(model.fsr_zero_heel_code), int(model.fsr_zero_fore_code), FSR_FULL_SCALE
        self._check_exact(model)
        lib.rx_reset(ctypes.byref(st), 1, 1)
        self.max_frames = max_frames
        self.codes = (ctypes.c_int32 * max_frames)()
        self.samples = (ctypes.c_double * (SAMPLE_STRIDE * max_frames))()
        self._addr = ctypes.addressof(st)
        self._codes_addr = ctypes.addressof(self.codes)
        self._samples_addr = ctypes.addressof(self.samples)
        batch = lib.rx_batch
        addr, ca, sa = (ctypes.c_void_p(a) for a in (self._addr, self._codes_addr, self._samples_addr))

        def run(n: int, ids: bytes, data: bytes) -> int:
            if n.__class__ is not int or ids.__class__ is not bytes or data.__class__ is not bytes:
                raise TypeError("receive kernel: run(int, bytes, bytes)")
            if not 0 <= n <= max_frames or len(ids) != 2 * n or len(data) != 8 * n:
                raise ValueError(f"receive kernel: {n} frames (at most {max_frames}) need {2 * n} id bytes and "
                                 f"{8 * n} data bytes, got {len(ids)} and {len(data)}")
            return batch(addr, n, ids, data, ca, sa)

        self.run = run
        unpack_sample = struct.Struct(f"={SAMPLE_STRIDE}d").unpack_from
        smv = memoryview(self.samples).cast("B")
        cmv = memoryview(self.codes).cast("B")
        code_structs: dict[int, struct.Struct] = {}

        def read_sample(k: int) -> tuple:
            """Completed sample k of the last `run` (16 floats)."""
            return unpack_sample(smv, 8 * SAMPLE_STRIDE * k)

        def read_codes(n: int) -> tuple:
            """The first n result codes of the last `run`."""
            st = code_structs.get(n)
            if st is None:
                st = code_structs[n] = struct.Struct(f"={n}i")
            return st.unpack_from(cmv, 0)

        self.read_sample = read_sample
        self.read_codes = read_codes

    @staticmethod
    def _check_exact(model) -> None:
        """The C laws mirror the Python ones only where its integer constants are ints (they are, by the
        SensorModelConfig schema); anything else keeps the Python path."""
        for name in ("loadcell_zero_code", "fsr_zero_heel_code", "fsr_zero_fore_code"):
            v = getattr(model, name)
            if not isinstance(v, int) or isinstance(v, bool):
                raise ValueError(f"SensorModelConfig.{name} must be an int for the receive kernel, got {v!r}")

    def reset(self, counters: bool = True, assembler: bool = True) -> None:
        """Forget the alive-counter history and/or the sample-id history (as `CounterChecker.reset` /
        `SampleAssembler.reset`)."""
        self._lib.rx_reset(ctypes.byref(self._state), int(counters), int(assembler))

    def counter_stats(self) -> dict[int, tuple[int, int, int, int]]:
        """frame id -> (ok, repeated, jumped, lost) for ids seen."""
        st = self._state
        out = {}
        for k in range(st.nframes):
            t = (st.cnt_ok[k], st.cnt_rep[k], st.cnt_jump[k], st.cnt_lost[k])
            if any(t):
                out[st.fr[k].id] = t
        return out

    def last_counters(self) -> dict[int, int]:
        """frame id -> last accepted alive counter (as `CounterChecker.last`)."""
        st = self._state
        return {st.fr[k].id: st.last_counter[k] for k in range(st.nframes) if st.last_counter[k] >= 0}

    def assembler_stats(self) -> dict[str, int]:
        st = self._state
        return {"completed": st.completed, "dropped_partial": st.dropped_partial, "stale_frames": st.stale_frames,
                "pending": st.npend, "last_id": None if st.last_sid < 0 else st.last_sid}
