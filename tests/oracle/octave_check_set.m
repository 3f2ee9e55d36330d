% Oracle: checks with GNU Octave that a .set written by mocapfix keeps every original field
% isequal (NaN-aware) to the original file's, and that phaseSpaceCorrected and
% phaseSpaceCorrectionInfo were added with the right class and size.
% With want_expected, phaseSpaceCorrectionInfo.expectedErrorMm must be there too: single
% T x M, NaN wherever the provenance says measured (code 1) or missing (0), finite and
% positive somewhere.
% Usage: octave-cli --eval "octave_check_set('orig.set', 'new.set', T, M[, want_expected])"
function octave_check_set(orig_file, new_file, T, M, want_expected)
  if nargin < 5
    want_expected = false;
  end
  a = load(orig_file, '-mat');
  b = load(new_file, '-mat');
  if isfield(a, 'EEG')
    a = a.EEG;
    b = b.EEG;
  end
  fa = fieldnames(a);
  fb = fieldnames(b);
  if ~isequal(fa, fb(1:numel(fa)))
    error('mocapfix:order', 'the fields changed order or names');
  end
  for i = 1:numel(fa)
    f = fa{i};
    if strcmp(f, 'etc')
      compare_except(a.etc, b.etc, {'audiomaze'}, 'etc');
      if isfield(a.etc, 'audiomaze')
        compare_except(a.etc.audiomaze, b.etc.audiomaze, {'phaseSpaceCorrected', 'phaseSpaceCorrectionInfo'}, 'etc.audiomaze');
      end
    elseif ~isequaln(a.(f), b.(f))
      error('mocapfix:differs', 'field %s differs', f);
    end
  end
  am = b.etc.audiomaze;
  c = am.phaseSpaceCorrected;
  d = am.phaseSpaceData;
  if isstruct(d)
    c = c.data;
    d = d.data;
  end
  if ~strcmp(class(c), class(d)) || ~isequal(size(c), size(d))
    error('mocapfix:corrected', 'phaseSpaceCorrected is %s %s, phaseSpaceData %s %s', class(c), mat2str(size(c)), class(d), mat2str(size(d)));
  end
  info = am.phaseSpaceCorrectionInfo;
  if ~isa(info.provenance, 'uint8') || ~isequal(size(info.provenance), [T M])
    error('mocapfix:info', 'provenance is %s %s', class(info.provenance), mat2str(size(info.provenance)));
  end
  if ~ischar(info.mocapfixVersion) || ~ischar(info.model) || ~isstruct(info.counts)
    error('mocapfix:info', 'the info struct is incomplete');
  end
  if want_expected
    if ~isfield(info, 'expectedErrorMm')
      error('mocapfix:expected', 'phaseSpaceCorrectionInfo has no expectedErrorMm');
    end
    e = info.expectedErrorMm;
    if ~isa(e, 'single') || ~isequal(size(e), [T M])
      error('mocapfix:expected', 'expectedErrorMm is %s %s', class(e), mat2str(size(e)));
    end
    kept = info.provenance <= 1;
    if any(~isnan(e(kept)))
      error('mocapfix:expected', 'expectedErrorMm has values where samples are measured or missing');
    end
    if ~any(isfinite(e(:)) & e(:) > 0)
      error('mocapfix:expected', 'expectedErrorMm has no expected error');
    end
    printf('expectedErrorMm %d values\n', sum(isfinite(e(:))));
  end
  printf('OK %d fields\n', numel(fa));
end

function compare_except(x, y, skip, where)
  fx = fieldnames(x);
  for i = 1:numel(fx)
    f = fx{i};
    if any(strcmp(f, skip))
      continue;
    end
    if ~isfield(y, f) || ~isequaln(x.(f), y.(f))
      error('mocapfix:differs', 'field %s.%s differs', where, f);
    end
  end
end
