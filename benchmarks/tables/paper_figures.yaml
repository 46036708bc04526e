# The paper's own figures, copied as printed in its Tables 3 and 4: each metric's mean±std
# over the paper's 5 runs. benchmarks/tables/cells.py reads them; the tables show them in
# their "paper" columns, beside ours, and compare orderings and changes against them.
#
# Table 3: row label -> dataset -> metric -> figure. ACIL has no grid-world figures ("—" in
# the paper): it needs negative trajectories, which the grid-world does not have.
table3:
  BC_Avg:
    sepsis: {jaccard: "0.5263±0.0011", mi_auc: "0.7862±0.0004", ma_auc: "0.7640±0.0002"}
    gridworld: {jaccard: "0.9170±0.0021", mi_auc: "0.9648±0.0002", ma_auc: "0.9643±0.0002"}
  BC_Prox:
    sepsis: {jaccard: "0.5275±0.0012", mi_auc: "0.7870±0.0009", ma_auc: "0.7643±0.0012"}
    gridworld: {jaccard: "0.9188±0.0040", mi_auc: "0.9645±0.0005", ma_auc: "0.9641±0.0004"}
  GAIL_Avg:
    sepsis: {jaccard: "0.5303±0.0012", mi_auc: "0.7887±0.0008", ma_auc: "0.7660±0.0005"}
    gridworld: {jaccard: "0.9233±0.0011", mi_auc: "0.9650±0.0003", ma_auc: "0.9647±0.0003"}
  GAIL_Prox:
    sepsis: {jaccard: "0.5305±0.0015", mi_auc: "0.7879±0.0007", ma_auc: "0.7651±0.0006"}
    gridworld: {jaccard: "0.9245±0.0028", mi_auc: "0.9651±0.0003", ma_auc: "0.9647±0.0003"}
  ACIL_Avg:
    sepsis: {jaccard: "0.5310±0.0018", mi_auc: "0.7883±0.0007", ma_auc: "0.7656±0.0005"}
  ACIL_Prox:
    sepsis: {jaccard: "0.5312±0.0008", mi_auc: "0.7889±0.0008", ma_auc: "0.7660±0.0005"}
  ConvBC_Avg:
    sepsis: {jaccard: "0.5517±0.0014", mi_auc: "0.8106±0.0014", ma_auc: "0.7856±0.0006"}
    gridworld: {jaccard: "0.9255±0.0031", mi_auc: "0.9659±0.0007", ma_auc: "0.9655±0.0009"}
  ConvBC_Prox:
    sepsis: {jaccard: "0.5514±0.0022", mi_auc: "0.8125±0.0014", ma_auc: "0.7875±0.0019"}
    gridworld: {jaccard: "0.9287±0.0019", mi_auc: "0.9664±0.0015", ma_auc: "0.9661±0.0017"}
  "FedSkill_Avg (Global)":
    sepsis: {jaccard: "0.5513±0.0013", mi_auc: "0.8068±0.0014", ma_auc: "0.7855±0.0016"}
    gridworld: {jaccard: "0.9218±0.0053", mi_auc: "0.9652±0.0015", ma_auc: "0.9651±0.0016"}
  "FedSkill_Avg (Local)":
    sepsis: {jaccard: "0.5508±0.0011", mi_auc: "0.8060±0.0021", ma_auc: "0.7849±0.0012"}
    gridworld: {jaccard: "0.9198±0.0026", mi_auc: "0.9648±0.0012", ma_auc: "0.9641±0.0015"}
  "FedSkill_Prox (Global)":
    sepsis: {jaccard: "0.5515±0.0016", mi_auc: "0.8071±0.0024", ma_auc: "0.7846±0.0011"}
    gridworld: {jaccard: "0.9216±0.0040", mi_auc: "0.9651±0.0010", ma_auc: "0.9648±0.0014"}
  "FedSkill_Prox (Local)":
    sepsis: {jaccard: "0.5491±0.0005", mi_auc: "0.8052±0.0042", ma_auc: "0.7828±0.0038"}
    gridworld: {jaccard: "0.9203±0.0021", mi_auc: "0.9649±0.0012", ma_auc: "0.9641±0.0009"}
  FedSkill:
    sepsis: {jaccard: "0.5511±0.0013", mi_auc: "0.8083±0.0015", ma_auc: "0.7858±0.0014"}
    gridworld: {jaccard: "0.9201±0.0066", mi_auc: "0.9650±0.0017", ma_auc: "0.9644±0.0018"}

# Table 4, the base-model study (sepsis only): row label -> metric -> figure.
table4:
  "Based Model": {jaccard: "0.5520±0.0019", mi_auc: "0.8077±0.0013", ma_auc: "0.7854±0.0005"}
  "(a) lambda_1 = 0": {jaccard: "0.5424±0.0023", mi_auc: "0.8028±0.0012", ma_auc: "0.7800±0.0028"}
  "(b) lambda_2 = 0": {jaccard: "0.5065±0.0316", mi_auc: "0.7729±0.0271", ma_auc: "0.7624±0.0126"}
  "(c) lambda_3 = 0": {jaccard: "0.5427±0.0015", mi_auc: "0.8007±0.0014", ma_auc: "0.7782±0.0014"}
  "(d) k = 1": {jaccard: "0.5298±0.0018", mi_auc: "0.7891±0.0015", ma_auc: "0.7656±0.0013"}
  "(d) k = 10": {jaccard: "0.5438±0.0024", mi_auc: "0.8022±0.0009", ma_auc: "0.7789±0.0005"}
  "(d) k = 20": {jaccard: "0.5460±0.0026", mi_auc: "0.8038±0.0016", ma_auc: "0.7824±0.0011"}
  "(d) k = 40": {jaccard: "0.5498±0.0016", mi_auc: "0.8067±0.0013", ma_auc: "0.7851±0.0007"}
  "(e) Hard-Skill": {jaccard: "0.5390±0.0014", mi_auc: "0.7975±0.0006", ma_auc: "0.7737±0.0014"}
