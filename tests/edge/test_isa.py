"""edge.isa: the host's instruction sets from /proc/cpuinfo text, and which INT8 forms are exact."""

import pytest

from edge import isa

# flags lines as the kernel prints them (trimmed to what matters plus neighbours)
ZEN2 = "processor\t: 0\nvendor_id\t: AuthenticAMD\nflags\t\t: fpu sse sse2 ssse3 fma sse4_1 sse4_2 avx f16c avx2 bmi2 sha_ni\n"
SKYLAKE = "flags\t\t: fpu sse2 avx avx2 avx512f avx512dq avx512cd avx512bw avx512vl\n"
ZEN4 = "flags\t\t: avx avx2 avx512f avx512dq avx512bw avx512vl avx512_bf16 avx512vbmi avx512_vnni avx512_bitalg\n"
ALDER = "flags\t\t: avx avx2 avx_vnni\n"
SAPPHIRE = "flags\t\t: avx2 avx512f avx512bw avx512_vnni avx512_bf16 amx_bf16 amx_tile amx_int8\n"
GRAVITON = "processor\t: 0\nFeatures\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics fphp asimdhp cpuid asimdrdm lrcpc dcpop asimddp\n"
ORIN = "Features\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics asimddp i8mm bf16\n"


@pytest.mark.parametrize("text,machine,want,kernel", [
    (ZEN2, "x86_64", {"x86_64", "avx2"}, isa.INT16_PAIRS),
    (SKYLAKE, "x86_64", {"x86_64", "avx2", "avx512"}, isa.INT16_PAIRS),
    (ZEN4, "x86_64", {"x86_64", "avx2", "avx512", "avx512_vnni", "avx512_bf16"}, isa.INT32_ACCUMULATE),
    (ALDER, "x86_64", {"x86_64", "avx2", "avx_vnni"}, isa.INT32_ACCUMULATE),
    (SAPPHIRE, "x86_64", {"x86_64", "avx2", "avx512", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_int8"}, isa.INT32_ACCUMULATE),
    (GRAVITON, "aarch64", {"arm64", "arm_dotprod"}, isa.INT32_ACCUMULATE),
    (ORIN, "aarch64", {"arm64", "arm_dotprod", "arm_i8mm"}, isa.INT32_ACCUMULATE),
    ("flags\t: sse2\n", "x86_64", {"x86_64"}, isa.NO_INT8),
])
def test_cpuinfo_parsing_and_kernel_class(text, machine, want, kernel):
    got = isa.parse_cpuinfo(text, machine)
    assert got == want
    assert isa.int8_kernel(got) == kernel
    assert got <= set(isa.ISA_NAMES)


def test_avx512f_without_bw_is_not_avx512():
    assert "avx512" not in isa.parse_cpuinfo("flags : avx2 avx512f\n", "x86_64")


def test_llvm_features_agree_with_cpuinfo():
    feats = ["sse2", "avx2", "avx512f", "avx512bw", "avx512vnni", "avx512bf16", "dotprod"]  # dotprod: ignored on x86
    assert isa.from_llvm_features(feats, "x86_64") == {"x86_64", "avx2", "avx512", "avx512_vnni", "avx512_bf16"}
    assert isa.from_llvm_features(["neon", "dotprod", "i8mm", "avx2"], "aarch64") == {"arm64", "arm_dotprod", "arm_i8mm"}


def test_exact_forms_follow_the_kernel():
    # without VNNI, U8S8 (and S8S8, which onnxruntime runs as U8S8 on x86) can saturate in int16
    assert isa.exact_forms({"x86_64", "avx2"}) == ("u8s8_rr", "u8u8")
    assert isa.exact_forms({"x86_64", "avx2", "avx512", "avx512_vnni"}) == isa.INT8_FORMS
    assert isa.exact_forms({"arm64"}) == isa.INT8_FORMS
    assert isa.exact_forms({"x86_64"}) == ()


def test_form_labels_are_consistent_with_exactness():
    hosts = [isa.parse_cpuinfo(t, m) for t, m in ((ZEN2, "x86_64"), (SKYLAKE, "x86_64"), (ZEN4, "x86_64"), (ALDER, "x86_64"),
                                                   (GRAVITON, "aarch64"))]
    for form in isa.INT8_FORMS:
        label = set(isa.form_isa(form))
        assert label <= set(isa.ISA_NAMES)
        for h in hosts:
            if h & label:  # a host a form is labelled for computes it exactly
                assert form in isa.exact_forms(h), (form, h)
    with pytest.raises(ValueError, match="u7s7"):
        isa.form_isa("u7s7")


def test_check_names_and_override(monkeypatch):
    assert isa.check_names(["avx2"], "x") == {"avx2"}
    with pytest.raises(ValueError, match="EARLAP_ISA: unknown instruction set 'avx1024'"):
        isa.check_names(["avx2", "avx1024"], "EARLAP_ISA")
    isa.host_isa.cache_clear()
    monkeypatch.setenv("EARLAP_ISA", "x86_64,avx2")
    try:
        assert isa.host_isa() == {"x86_64", "avx2"}
    finally:
        monkeypatch.delenv("EARLAP_ISA")
        isa.host_isa.cache_clear()
    real = isa.host_isa()
    assert real and real <= set(isa.ISA_NAMES)
    assert "no VNNI" in isa.describe({"x86_64", "avx2"}) and "every INT8 form exact" in isa.describe({"arm64"})
